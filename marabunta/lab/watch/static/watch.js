// marabunta watch: draws the newest snapshot the server pushed, at the browser's own rate.
"use strict";
(function () {
  const canvas = document.getElementById("arena");
  const ctx = canvas.getContext("2d");
  const $ = (id) => document.getElementById(id);
  let latest = null;      // newest snapshot received
  let drawnSeq = -1;      // the snapshot drawn last
  let seq = 0;
  let lastTable = 0;
  const TABLE_ROWS = 300; // more robots than this: the table lists the silent ones first
  window.watch = { snapshot: null, drawn: {}, received: 0 };

  function connect() {
    const ws = new WebSocket(`ws://${location.host}/ws`);
    ws.onopen = () => { $("link").textContent = "live"; $("link").className = "up"; };
    ws.onmessage = (ev) => {
      latest = JSON.parse(ev.data);
      seq += 1;
      window.watch.snapshot = latest;
      window.watch.received = seq;
      figures(latest);
    };
    ws.onclose = () => {
      $("link").textContent = "disconnected: retrying"; $("link").className = "down";
      setTimeout(connect, 1000);
    };
  }

  function fmt(v, digits) { return v === null || v === undefined ? "–" : v.toFixed(digits); }
  const deg = (r) => r * 180 / Math.PI;

  function figures(s) {
    $("robots-seen").textContent = s.robots_seen;
    $("robots-known").textContent = s.robots_known;
    $("h2n").textContent = s.h2n === null ? "–" : s.h2n.toFixed(3);
    $("frames").textContent = s.frames;
    $("window").textContent = s.window
      ? `${s.window.seconds.toFixed(1)} s (${s.window.source}), N = ${s.N}` +
        (s.window.coverage < 0.99 ? `, ${(100 * s.window.coverage).toFixed(0)} % heard` : "")
      : "–";
    const now = performance.now();
    if (s.robots.length <= TABLE_ROWS || now - lastTable > 500) { table(s); lastTable = now; }
  }

  function table(s) {
    let robots = s.robots;
    let note = "";
    if (robots.length > TABLE_ROWS) {
      robots = robots.filter((r) => r.silent || r.leader)
        .concat(robots.filter((r) => !r.silent && !r.leader)).slice(0, TABLE_ROWS);
      note = `${s.robots.length} robots: the silent ones and the first ${TABLE_ROWS} listed`;
    }
    const rows = robots.map((r) => {
      const cls = [r.silent ? "silent" : "", r.leader ? "leader" : ""].join(" ");
      const svc = r.service ? r.service.state : "";
      return `<tr data-id="${r.id}" class="${cls}"><td>${r.id}${r.leader ? " L" : ""}</td>` +
        `<td>${fmt(deg(r.heading), 1)}</td><td>${r.relative === null ? "–" : fmt(deg(r.relative), 1)}</td>` +
        `<td>${fmt(r.H, 3)}</td><td>${fmt(r.rate, 1)}</td><td>${fmt(r.age, 2)}</td>` +
        `<td>${r.silent ? "silent" : "heard"}</td><td>${svc}</td></tr>`;
    });
    $("robots").innerHTML = rows.join("");
    $("table-note").textContent = note;
  }

  function draw() {
    requestAnimationFrame(draw);
    if (latest === null || drawnSeq === seq) return;
    drawnSeq = seq;
    const s = latest;
    const w = canvas.width, h = canvas.height;
    ctx.clearRect(0, 0, w, h);
    if (!s.robots.length) return;
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const r of s.robots) {
      x0 = Math.min(x0, r.x); x1 = Math.max(x1, r.x); y0 = Math.min(y0, r.y); y1 = Math.max(y1, r.y);
    }
    const span = Math.max(x1 - x0, y1 - y0, 1.0) * 1.1;
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    const scale = (w - 40) / span;
    const px = (x) => w / 2 + (x - cx) * scale;
    const py = (y) => h / 2 - (y - cy) * scale;
    ctx.strokeStyle = "#eee"; ctx.lineWidth = 1;
    const grid = Math.pow(10, Math.floor(Math.log10(span)));
    for (let g = Math.ceil((cx - span / 2) / grid) * grid; g < cx + span / 2; g += grid) {
      ctx.beginPath(); ctx.moveTo(px(g), 0); ctx.lineTo(px(g), h); ctx.stroke();
    }
    for (let g = Math.ceil((cy - span / 2) / grid) * grid; g < cy + span / 2; g += grid) {
      ctx.beginPath(); ctx.moveTo(0, py(g)); ctx.lineTo(w, py(g)); ctx.stroke();
    }
    ctx.fillStyle = "#777"; ctx.font = "11px sans-serif";
    ctx.fillText(`grid ${grid} m`, 6, h - 6);
    const size = Math.max(3, Math.min(12, 240 / Math.sqrt(s.robots.length)));
    const drawn = {};
    for (const r of s.robots) {
      const X = px(r.x), Y = py(r.y), a = r.heading;
      drawn[r.id] = a;
      ctx.save();
      ctx.translate(X, Y);
      ctx.rotate(-a);  // heading is CCW from +x; the canvas y axis points down
      ctx.beginPath();
      ctx.moveTo(size, 0); ctx.lineTo(-size * 0.7, size * 0.55); ctx.lineTo(-size * 0.7, -size * 0.55);
      ctx.closePath();
      if (r.silent) {
        ctx.strokeStyle = "#999"; ctx.lineWidth = 1; ctx.stroke();
      } else {
        const rel = r.relative === null ? 0 : r.relative;
        ctx.fillStyle = r.leader ? "#222" : `hsl(${(deg(rel) + 360) % 360}, 70%, 45%)`;
        ctx.fill();
        if (r.leader) { ctx.strokeStyle = "#d00"; ctx.lineWidth = 2; ctx.stroke(); }
      }
      ctx.restore();
    }
    window.watch.drawn = drawn;
  }

  connect();
  requestAnimationFrame(draw);
})();
