"""``marabunta theory ...`` command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from marabunta.cli import main
from marabunta.lab import theory as th
from marabunta.lab.theory import figures


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        code = main(["theory", *argv])
    except SystemExit as exc:  # argparse usage errors
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def test_response_text_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["response", "--model", "ring", "--n", "300", "--k", "30", "--omega", "0.001", "0.1"]
    code, out, _ = run(capsys, *argv)
    assert code == 0 and "H2" in out and len(out.strip().splitlines()) == 4
    code, out, _ = run(capsys, *argv, "--json")
    data = json.loads(out)
    assert data["omega"] == [0.001, 0.1] and data["k"] == 30 and data["model"] == "ring"
    assert np.allclose(data["H2"], th.h2_dense(th.ring(300, 30), [0.001, 0.1]), rtol=1e-9)


def test_response_other_models_and_omega0(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(
        capsys, "response", "--model", "random", "--n", "30", "--k", "4", "--omega", "0.1",
        "--samples", "2", "--omega0", "2", "--json",
    )  # fmt: skip
    data = json.loads(out)
    assert code == 0 and data["samples"] == 2 and data["omega0"] == 2.0
    dense = [th.h2_dense(th.random_regular(31, 4, seed=s), 0.05) for s in (0, 1)]
    assert data["H2"][0] == pytest.approx(float(np.mean(dense)), rel=1e-9)
    code, out, _ = run(
        capsys, "response", "--model", "mesh", "--n", "35", "--k", "8", "--omega", "1"
    )
    assert code == 0


def test_optimal_k_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(
        capsys, "optimal-k", "--model", "ring", "--n", "2048", "--omega", "0.01", "1e-4", "--json"
    )
    data = json.loads(out)
    assert code == 0 and data["k_star"] == [22, 2048]


def test_frequencies_and_fit(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "frequencies", "--n", "256", "--json")
    data = json.loads(out)
    assert code == 0 and set(data) >= {"k30_beats_all", "k10_beats_k30", "k2_optimal"}
    assert data["k10_beats_k30"] < data["k2_optimal"] and data["paper"] == {}
    code, out, _ = run(capsys, "frequencies", "--n", "256")
    assert code == 0 and "k=2 is optimal above" in out
    code, out, _ = run(capsys, "fit", "--model", "ring", "--n", "512", "--json")
    data = json.loads(out)
    assert code == 0 and {"K0", "gamma", "K0_err", "gamma_err", "omega_jump"} <= set(data)
    assert data["gamma"] == pytest.approx(0.578, abs=1e-3)  # docs/theory.md, N = 512
    assert data["K0"] == pytest.approx(1.459, abs=1e-3)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["response", "--n", "2048", "--k", "31", "--omega", "0.1"], "even"),
        (["response", "--n", "20", "--k", "22", "--omega", "0.1"], "k must be <="),
        (["response", "--model", "mesh", "--n", "35", "--k", "6", "--omega", "1"], "multiple of 4"),
        (["response", "--model", "mesh", "--n", "30", "--k", "4", "--omega", "1"], "L²"),
        (["response", "--n", "20", "--k", "4", "--omega", "0"], "> 0"),
        (["response", "--n", "20", "--k", "4", "--omega", "-1"], "> 0"),
        (["response", "--n", "20", "--k", "4", "--omega", "1", "--omega0", "0"], "omega0"),
        (["response", "--model", "tree", "--n", "20", "--k", "4", "--omega", "1"], "--model"),
        (["response", "--n", "20", "--k", "4"], "required"),
        (["optimal-k", "--n", "0", "--omega", "1"], "--n"),
        (["frequencies", "--n", "20"], "--n"),
        (["fit", "--n", "64", "--omega-min", "1", "--omega-max", "0.1"], "omega-min"),
        (["figure", "nope", "--out", "x"], "unknown figure"),
        (["figure"], "NAME"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(
    capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_figure_list_names_every_figure(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "figure", "--list")
    assert code == 0
    for name in ("1-left", "1-right", "2-top-left", "2-top-right", "2-bottom", "4b", "4c"):
        assert name in out
    assert figures.FIGURES["2-bottom"] == "marabunta.lab.theory.anneal:figure_2_bottom"
    assert figures.FIGURES["4c"] == "marabunta.lab.theory.simulate:figure_4c"


def test_figure_with_missing_module_is_a_clear_error(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    monkeypatch.setitem(figures.FIGURES, "4c", "marabunta.lab.theory.no_such:figure_4c")
    code, _, err = run(capsys, "figure", "4c", "--out", str(tmp_path))
    assert code == 1 and "not available" in err and "Traceback" not in err
    monkeypatch.setitem(figures.FIGURES, "4c", "marabunta.lab.theory.graphs:no_such_fn")
    code, _, err = run(capsys, "figure", "4c", "--out", str(tmp_path))
    assert code == 1 and "no function" in err


def test_figure_failure_inside_function_is_a_clear_error(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    def broken(out, progress):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(figures, "figure_1_left", broken)
    code, _, err = run(capsys, "figure", "1-left", "--out", str(tmp_path))
    assert code == 1 and "figure 1-left failed" in err and "boom" in err


def test_figure_1_left_writes_csv_and_png(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    code, out, err = run(capsys, "figure", "1-left", "--out", str(tmp_path / "figs"))
    assert code == 0
    csv_path = tmp_path / "figs" / "figure_1_left.csv"
    png = tmp_path / "figs" / "figure_1_left.png"
    assert csv_path.exists() and png.stat().st_size > 1000
    assert str(csv_path) in out and "%" in err  # progress on stderr
    header = csv_path.read_text().splitlines()[0].split(",")
    assert header[0] == "omega" and "H2_k2048" in header


def test_figure_1_right_and_2_top_left_small(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """The figure code paths on small sizes (the real sizes run in minutes)."""
    monkeypatch.setattr(figures, "FIG1_RIGHT_NS", (64, 128))
    monkeypatch.setattr(
        figures,
        "fig2_models",
        lambda: [
            ("ring", "ring", 48),
            ("mesh", "mesh", 48),
            ("cave", "caveman", 47),
            ("random", "random", 48),
        ],
    )
    monkeypatch.setattr(figures, "FIG2_RANDOM_SAMPLES", 1)
    seen: list[float] = []
    paths = figures.run_figure("1-right", tmp_path, lambda f, _m: seen.append(f))
    assert [p.suffix for p in paths] == [".csv", ".csv", ".png"]
    assert seen and max(seen) == pytest.approx(1.0)
    fit_rows = (tmp_path / "figure_1_right_fit.csv").read_text().splitlines()
    assert fit_rows[0].startswith("N,K0,gamma") and fit_rows[-1].startswith("pooled")
    paths = figures.run_figure("2-top-left", tmp_path, lambda f, _m: None)
    rows = (tmp_path / "figure_2_top_left.csv").read_text().splitlines()
    assert {r.split(",")[0] for r in rows[1:]} == {"ring", "mesh", "caveman", "random"}
    assert paths[-1].stat().st_size > 1000
