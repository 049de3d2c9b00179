// InstructMPC operator console. Plain JS, no dependencies. Every piece of text that comes from
// the server (instructions, contexts, radar reports, errors) is written with textContent, never
// parsed as HTML, so an instruction like "<script>" is displayed as characters.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  let S = null;            // the full state, kept current by the event stream
  let barRows = [];        // one {name, fill, val} per scenario
  let fetching = null;
  let stepsTouched = false; // the operator's own steps count stays; otherwise it follows the default
  const MIN_VIEW = 2.6;    // half-width of the plotted square (m); grows to keep both robots in view
  const PUSH_SCALE = 0.11; // arrow length (m) per unit of velocity push

  // ---------------------------------------------------------------- state -------------------
  function fetchState() {
    if (fetching) return fetching;
    fetching = fetch("/api/state", { cache: "no-store" })
      .then((r) => r.json())
      .then((s) => { S = s; renderAll(); })
      .catch(() => {})
      .finally(() => { fetching = null; });
    return fetching;
  }

  function onStep(ev) {
    if (!S || ev.episode !== S.episode || ev.t !== S.trail.length) { // gap or new episode
      fetchState();
      return;
    }
    for (const [k, v] of Object.entries(ev)) if (k !== "type") S[k] = v;
    S.trail.push(ev.position);
    S.classic_trail.push(ev.classic_position);
    renderStep();
  }

  function onInstruction(ev) {
    if (!S) return;
    for (const h of S.history) if (h.status === "pending") h.status = "superseded";
    S.history.push(ev.entry);
    S.pending = ev.entry;
    renderHistory();
  }

  // an entry changed: took effect (`applied`) or stopped being in force (`ended`: expired or replaced)
  function onEntry(ev) {
    if (!S) return;
    const i = S.history.findIndex((h) => h.id === ev.entry.id);
    if (i >= 0) S.history[i] = ev.entry; else S.history.push(ev.entry);
    if (S.pending && S.pending.id === ev.entry.id) S.pending = null;
    if (ev.entry.status === "applied") S.instruction = ev.entry;
    else if (S.instruction && S.instruction.id === ev.entry.id) S.instruction = null;
    renderHistory();
  }

  // ---------------------------------------------------------------- rendering ---------------
  const fmt = (v, d = 1) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));

  function renderAll() {
    if (!S) return;
    buildBars();
    renderHistory();
    renderEpisodes();
    $("threshold").textContent = S.threshold;
    $("limit").textContent = S.limits.max_instruction_chars;
    $("instruction").maxLength = S.limits.max_instruction_chars;
    const steps = $("instruction-steps");
    steps.max = String(S.limits.max_instruction_steps);
    if (!stepsTouched) steps.value = String(S.limits.instruction_steps);
    $("foot-run").textContent = `run dir ${S.run_dir} · wind seed ${S.seed}`;
    updateCounter();
    renderStep();
  }

  function renderStep() {
    const st = $("status");
    st.dataset.status = S.status;
    st.textContent = S.status;
    $("episode").textContent = S.episode === null ? "–" : S.episode;
    $("step").textContent = `${S.t} / ${S.T}`;
    $("gust").hidden = !S.gust;
    $("measured-rate").textContent = fmt(S.measured_rate, 1);
    $("pause-btn").textContent = S.paused ? "Resume" : "Pause";
    setRateSlider(S.rate);
    $("radar-toggle").checked = !!S.radar_enabled;
    $("radar-text").textContent = S.radar || "–";
    const err = $("error");
    err.hidden = !S.error;
    err.textContent = S.error || "";

    $("context").textContent = S.context;
    const src = $("context-source");
    src.dataset.source = S.context_source;
    src.textContent = S.context_source;
    // how long the context lasts: an instruction counts its steps down, the feed has none
    const left = S.context_steps_left;
    const cs = $("context-steps");
    cs.dataset.left = left === null || left === undefined ? "" : String(left);
    if (S.context_source !== "operator") cs.textContent = "feed";
    else if (left > 0) cs.textContent = `${left} more step${left === 1 ? "" : "s"}`;
    else cs.textContent = "last step; the feed returns";

    renderBars();
    $("cost").textContent = fmt(S.cost);
    $("classic-cost").textContent = fmt(S.classic_cost);
    if (S.classic_cost > 0) {
      const g = (100 * (S.cost - S.classic_cost)) / S.classic_cost;
      $("gap").textContent = `InstructMPC ${g <= 0 ? "−" : "+"}${Math.abs(g).toFixed(1)} % vs classic (running, step ${S.t})`;
    } else {
      $("gap").textContent = "–";
    }
    $("pairs").textContent = S.pairs;
    $("rounds").textContent = S.rounds;
    const tr = $("training");
    tr.dataset.training = String(!!S.training);
    tr.textContent = S.training ? "DPO round running" : "idle";
    const into = Math.max(0, S.pairs - S.rounds * S.threshold);
    const frac = Math.min(1, into / S.threshold);
    $("progress").style.width = `${(100 * frac).toFixed(1)}%`;
    $("progress-label").textContent = S.training
      ? "control keeps the previous adapter while the round trains"
      : `${Math.min(into, S.threshold)} / ${S.threshold} pairs toward round ${S.rounds + 1}`;
    draw();
  }

  function buildBars() {
    const box = $("bars");
    if (barRows.length === S.scenarios.length && barRows.every((r, i) => r.name === S.scenarios[i])) return;
    box.replaceChildren();
    barRows = S.scenarios.map((name) => {
      const label = document.createElement("span");
      label.className = "bar-name";
      label.textContent = name;
      const track = document.createElement("div");
      track.className = "bar-track";
      const fill = document.createElement("div");
      fill.className = "bar-fill";
      fill.dataset.scenario = name;
      track.appendChild(fill);
      const val = document.createElement("span");
      val.className = "bar-val";
      box.append(label, track, val);
      return { name, label, fill, val };
    });
  }

  function renderBars() {
    const p = S.probabilities || [];
    let top = -1;
    p.forEach((v, i) => { if (top < 0 || v > p[top]) top = i; });
    barRows.forEach((r, i) => {
      const v = p[i] ?? 0;
      r.fill.style.width = `${(100 * v).toFixed(2)}%`;
      r.fill.dataset.p = String(v);
      r.val.textContent = v.toFixed(3);
      for (const el of [r.label, r.fill, r.val]) el.classList.toggle("top", i === top);
    });
    $("argmax").textContent = top >= 0 ? `most likely: ${S.scenarios[top]}` : "";
  }

  function renderHistory() {
    const list = $("history");
    const items = S.history.slice().reverse();
    list.replaceChildren(...items.map((h) => {
      const li = document.createElement("li");
      const meta = document.createElement("div");
      meta.className = "meta";
      const when = h.applied_step !== null && h.applied_step !== undefined
        ? `#${h.id} · ep ${h.applied_episode ?? h.episode} · from step ${h.applied_step} · `
        : `#${h.id} · ep ${h.episode} · sent at step ${h.received_step} · `;
      meta.append(document.createTextNode(`${when}for ${h.steps ?? "?"} step${h.steps === 1 ? "" : "s"} · `));
      const st = document.createElement("span");
      st.className = `st-${h.status}`;
      st.textContent = h.status;
      meta.append(st);
      const text = document.createElement("div");
      text.className = "text";
      text.textContent = h.text;
      li.append(meta, text);
      return li;
    }));
    $("history-count").textContent = `${S.history.length} kept`;
  }

  function renderEpisodes() {
    const body = $("episodes");
    const rows = S.episodes.slice(-5).reverse().map((e) => {
      const tr = document.createElement("tr");
      for (const v of [e.episode, fmt(e.cost), fmt(e.classic_cost)]) {
        const td = document.createElement("td");
        td.textContent = String(v);
        tr.appendChild(td);
      }
      return tr;
    });
    body.replaceChildren(...rows);
  }

  // ---------------------------------------------------------------- canvas ------------------
  const canvas = $("plant-canvas");
  const g = canvas.getContext("2d");

  function fitCanvas() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(canvas.clientWidth * dpr);
    if (w > 0 && canvas.width !== w) { canvas.width = w; canvas.height = w; }
  }

  function draw() {
    fitCanvas();
    const W = canvas.width;
    let VIEW = MIN_VIEW;
    if (S && S.trail) {
      for (const p of S.trail.concat(S.classic_trail)) VIEW = Math.max(VIEW, Math.abs(p[0]) + 0.3, Math.abs(p[1]) + 0.3);
    }
    const s = W / (2 * VIEW);
    const X = (p) => W / 2 + p[0] * s;
    const Y = (p) => W / 2 - p[1] * s;
    g.clearRect(0, 0, W, W);
    // grid and compass
    g.lineWidth = 1;
    g.strokeStyle = "#18202a";
    for (let v = -Math.floor(VIEW); v <= Math.floor(VIEW); v += 1) {
      g.beginPath(); g.moveTo(X([v, -VIEW]), Y([v, -VIEW])); g.lineTo(X([v, VIEW]), Y([v, VIEW])); g.stroke();
      g.beginPath(); g.moveTo(X([-VIEW, v]), Y([-VIEW, v])); g.lineTo(X([VIEW, v]), Y([VIEW, v])); g.stroke();
    }
    g.fillStyle = "#5b6673";
    g.font = `${Math.round(W / 48)}px sans-serif`;
    g.textAlign = "center"; g.textBaseline = "middle";
    g.fillText("N", W / 2, W * 0.025); g.fillText("S", W / 2, W * 0.975);
    g.fillText("W", W * 0.025, W / 2); g.fillText("E", W * 0.975, W / 2);
    if (!S || !S.path) return;
    // target path
    g.setLineDash([6, 5]); g.strokeStyle = "#5b6673"; g.lineWidth = 1.5;
    polyline(S.path, X, Y); g.setLineDash([]);
    // trails (the shadow's dashed on top, so it stays visible where the two coincide)
    g.lineWidth = 2.4; g.strokeStyle = "rgba(57,197,230,0.9)"; polyline(S.trail, X, Y);
    g.setLineDash([5, 4]); g.lineWidth = 1.6; g.strokeStyle = "rgba(240,166,64,0.85)"; polyline(S.classic_trail, X, Y);
    g.setLineDash([]);
    // target marker
    const tg = S.target;
    g.strokeStyle = "#c9d1d9"; g.lineWidth = 1.5;
    g.beginPath(); g.moveTo(X(tg) - 7, Y(tg)); g.lineTo(X(tg) + 7, Y(tg)); g.moveTo(X(tg), Y(tg) - 7); g.lineTo(X(tg), Y(tg) + 7); g.stroke();
    // robot, then the shadow as a larger ring around its own position
    const rp = S.position;
    g.fillStyle = "#39c5e6";
    g.beginPath(); g.arc(X(rp), Y(rp), W / 85, 0, 2 * Math.PI); g.fill();
    g.strokeStyle = "#0a0e13"; g.lineWidth = 2; g.stroke();
    const cp = S.classic_position;
    g.strokeStyle = "#f0a640"; g.lineWidth = 2.5;
    g.beginPath(); g.arc(X(cp), Y(cp), W / 55, 0, 2 * Math.PI); g.stroke();
    // arrows: where the last step's wind actually pushed, and where the forecast said it would
    arrow(rp, S.wind_push, "rgba(201,209,217,0.75)", [4, 3], X, Y, s);
    arrow(rp, S.forecast_push, "#e062d8", [], X, Y, s);
  }

  function polyline(pts, X, Y) {
    if (!pts || pts.length < 2) return;
    g.beginPath();
    g.moveTo(X(pts[0]), Y(pts[0]));
    for (let i = 1; i < pts.length; i++) g.lineTo(X(pts[i]), Y(pts[i]));
    g.stroke();
  }

  function arrow(from, push, color, dash, X, Y, s) {
    const dx = push[0] * PUSH_SCALE, dy = push[1] * PUSH_SCALE;
    const len = Math.hypot(dx, dy);
    if (len * s < 4) return; // nothing worth drawing (calm)
    const to = [from[0] + dx, from[1] + dy];
    const a = Math.atan2(-(dy), dx);
    const h = Math.max(7, Math.min(14, len * s * 0.3));
    g.strokeStyle = color; g.fillStyle = color; g.lineWidth = 2.5; g.setLineDash(dash);
    g.beginPath(); g.moveTo(X(from), Y(from)); g.lineTo(X(to), Y(to)); g.stroke();
    g.setLineDash([]);
    g.beginPath();
    g.moveTo(X(to), Y(to));
    g.lineTo(X(to) - h * Math.cos(a - 0.4), Y(to) - h * Math.sin(a - 0.4));
    g.lineTo(X(to) - h * Math.cos(a + 0.4), Y(to) - h * Math.sin(a + 0.4));
    g.closePath(); g.fill();
  }

  // ---------------------------------------------------------------- controls ----------------
  async function post(path, body) {
    const r = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
    let data = {};
    try { data = await r.json(); } catch (_) { /* non-JSON error page */ }
    return { ok: r.ok, status: r.status, data };
  }

  function feedback(msg, kind) {
    const f = $("feedback");
    f.textContent = msg;
    f.className = `feedback ${kind || ""}`;
  }

  function updateCounter() {
    const box = $("instruction");
    const limit = S ? S.limits.max_instruction_chars : box.maxLength;
    const c = $("counter");
    c.textContent = `${box.value.length} / ${limit}`;
    c.classList.toggle("full", box.value.length >= limit);
  }

  $("instruction-steps").addEventListener("input", () => { stepsTouched = true; });
  $("instruction").addEventListener("input", updateCounter);
  $("instruction").addEventListener("keydown", (e) => {
    if (e.key === "Enter" && !e.shiftKey) { e.preventDefault(); $("instruction-form").requestSubmit(); }
  });
  $("instruction-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const box = $("instruction");
    const text = box.value;
    if (!text.trim()) { feedback("type an instruction first", "bad"); return; }
    const steps = Number($("instruction-steps").value);
    if (!Number.isInteger(steps) || steps < 1) { feedback("steps must be a whole number >= 1", "bad"); return; }
    try {
      const r = await post("/api/instruction", { text, steps });
      if (r.ok) {
        box.value = "";
        updateCounter();
        feedback(`accepted: applies from step ${r.data.applies_from_step} for ${r.data.applies_for_steps} steps`, "ok");
      } else {
        feedback(`${r.status}: ${r.data.error || "rejected"}`, "bad");
      }
    } catch (err) {
      feedback(`not sent: ${err}`, "bad");
    }
  });

  $("pause-btn").addEventListener("click", () => { if (S) post("/api/pause", { paused: !S.paused }).then(fetchState); });
  $("radar-toggle").addEventListener("change", (e) => { post("/api/radar", { enabled: e.target.checked }); });
  $("radar-use").addEventListener("click", () => {
    if (S && S.radar) { $("instruction").value = S.radar; updateCounter(); $("instruction").focus(); }
  });

  // logarithmic slider: 0..100 -> [min_rate, max_rate]
  const sliderToRate = (v) => {
    const lo = S ? S.limits.min_rate : 0.2, hi = S ? S.limits.max_rate : 50;
    return lo * Math.pow(hi / lo, v / 100);
  };
  const rateToSlider = (r) => {
    const lo = S ? S.limits.min_rate : 0.2, hi = S ? S.limits.max_rate : 50;
    return (100 * Math.log(r / lo)) / Math.log(hi / lo);
  };
  let sliding = false;
  function setRateSlider(rate) {
    if (!sliding) $("rate").value = String(Math.round(rateToSlider(rate)));
    $("rate-value").textContent = fmt(sliding ? sliderToRate(Number($("rate").value)) : rate, 1);
  }
  $("rate").addEventListener("input", () => { sliding = true; $("rate-value").textContent = fmt(sliderToRate(Number($("rate").value)), 1); });
  $("rate").addEventListener("change", () => {
    const r = Math.round(sliderToRate(Number($("rate").value)) * 100) / 100;
    post("/api/rate", { steps_per_second: r }).finally(() => { sliding = false; });
  });

  window.addEventListener("resize", () => { if (S) draw(); });

  // ---------------------------------------------------------------- event stream ------------
  function connect() {
    const es = new EventSource("/api/events");
    const conn = $("conn");
    es.onopen = () => { conn.dataset.conn = "live"; conn.textContent = "live"; };
    es.onerror = () => { conn.dataset.conn = "lost"; conn.textContent = "reconnecting"; }; // EventSource retries
    es.addEventListener("state", (m) => { S = JSON.parse(m.data).state; renderAll(); });
    es.addEventListener("step", (m) => onStep(JSON.parse(m.data)));
    es.addEventListener("instruction", (m) => onInstruction(JSON.parse(m.data)));
    es.addEventListener("applied", (m) => onEntry(JSON.parse(m.data)));
    es.addEventListener("ended", (m) => onEntry(JSON.parse(m.data)));
    es.addEventListener("controls", (m) => {
      if (!S) return;
      const ev = JSON.parse(m.data);
      for (const k of ["status", "paused", "rate", "radar_enabled"]) S[k] = ev[k];
      renderStep();
    });
    for (const t of ["episode", "status", "resync"]) es.addEventListener(t, () => fetchState());
  }

  draw();
  fetchState();
  connect();
})();
