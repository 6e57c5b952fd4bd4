// The annotator's workbench in the Viser page: what Viser's widgets cannot do by themselves.
//
// - Clicking a row of the episode table opens that episode; clicking a column header sorts by it.
// - Over the "stage labels" chart, every stage boundary has a handle: drag it to move the boundary; a click
//   elsewhere on the chart moves the playhead there.
// - The window's size is reported, so the server sizes the panels to it.
//
// Messages go to the server through one hidden Viser text input (the bridge): its value is a JSON list of the
// recent messages, each with a sequence number. Viser coalesces quick updates of one input (the last value wins),
// so the value carries the last few messages and the server runs those it has not seen.
// The bridge is found by the nonce the server put in it and in `.msbot-boot`; the state the handles need (steps,
// boundaries, stage names) is read from the `.msbot-state` element the server updates.
(() => {
  if (window.__msbotWorkbench) return;
  const W = (window.__msbotWorkbench = { seq: 0, recent: [], sent: [] });
  // read each time: after a reconnect the server's new session puts a new nonce in a new bridge
  const nonceNow = () => document.querySelector(".msbot-boot")?.dataset.bridge;

  let bridge = null;
  function findBridge() {
    const nonce = nonceNow();
    if (bridge && bridge.isConnected && bridge.dataset.msbotBridge === nonce) return bridge;
    bridge = Array.from(document.querySelectorAll("input")).find(
      (i) => i.value === nonce || i.dataset.msbotBridge === nonce);
    if (!bridge) return null;
    bridge.dataset.msbotBridge = nonce;
    // hide the bridge's row: the highest ancestor that holds no other input
    let box = bridge;
    while (box.parentElement && box.parentElement.querySelectorAll("input").length === 1) box = box.parentElement;
    box.style.display = "none";
    return bridge;
  }

  W.send = (msg) => {
    const input = findBridge();
    if (!input) return false;
    if (W.nonce !== nonceNow()) {       // a new session: nothing of the old one's is replayed to it
      W.nonce = nonceNow();
      W.recent = [];
      if (msg.cmd !== "size") sized = null;
    }
    msg.seq = ++W.seq;
    W.recent.push(msg);
    W.recent = W.recent.slice(-16);
    W.sent.push(msg);
    const set = Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, "value").set;
    set.call(input, JSON.stringify({ nonce: nonceNow(), messages: W.recent }));
    input.dispatchEvent(new Event("input", { bubbles: true }));
    return true;
  };

  // ---- episode table: rows open, headers sort
  document.addEventListener("click", (e) => {
    const th = e.target.closest("th[data-sort]");
    if (th) return void W.send({ cmd: "sort", key: th.dataset.sort });
    const tr = e.target.closest("tr[data-episode]");
    if (tr) W.send({ cmd: "open", id: tr.dataset.episode });
  });

  // ---- stage timeline: boundary handles
  const state = () => {
    const s = document.querySelector(".msbot-state");
    if (!s || s.dataset.steps === undefined) return null;
    return { n: +s.dataset.steps, b: s.dataset.boundaries ? s.dataset.boundaries.split(",").map(Number) : [],
             names: (s.dataset.names || "").split("|") };
  };
  const stageChart = () => Array.from(document.querySelectorAll(".uplot")).find(
    (u) => u.querySelector(".u-title")?.textContent === "stage labels");
  // x scale of every chart: steps -0.5 .. n-0.5 across the plotting area (.u-over)
  const xOf = (step, n, w) => ((step + 0.5) / n) * w;
  const stepOf = (x, n, w) => Math.round((x / w) * n - 0.5);

  let drag = null;
  function sync() {
    const st = state(), chart = stageChart();
    if (!st || !chart || drag) return;
    const over = chart.querySelector(".u-over");
    if (!over) return;
    const w = over.clientWidth;
    let layer = over.querySelector(".msbot-handles");
    if (!layer) {
      layer = document.createElement("div");
      layer.className = "msbot-handles";
      layer.style.cssText = "position:absolute;inset:0;pointer-events:none";
      over.appendChild(layer);
      over.addEventListener("pointerdown", seekOrGrab);
    }
    while (layer.children.length > st.b.length) layer.lastChild.remove();
    while (layer.children.length < st.b.length) layer.appendChild(handle(layer.children.length));
    st.b.forEach((b, k) => {
      const h = layer.children[k];
      // a boundary is the first step of the next stage: its handle sits on that step's left edge
      h.style.left = `${xOf(b - 0.5, st.n, w) - 7}px`;
      h.title = `boundary ${k + 1}: ${st.names[k] || ""} > ${st.names[k + 1] || ""} at step ${b} (drag to move)`;
    });
  }
  function handle(k) {
    const h = document.createElement("div");
    h.className = "msbot-boundary";
    h.dataset.k = k;
    h.style.cssText = "position:absolute;top:0;bottom:0;width:14px;cursor:ew-resize;pointer-events:auto;" +
      "display:flex;justify-content:center;z-index:5";
    h.innerHTML = '<div style="width:3px;height:100%;background:#111;opacity:.75;border-radius:2px"></div>' +
      '<div style="position:absolute;top:-2px;width:12px;height:12px;background:#111;border-radius:3px"></div>';
    return h;
  }
  function seekOrGrab(e) {
    const st = state();
    const over = e.currentTarget;
    if (!st || e.button !== 0) return;
    const rect = over.getBoundingClientRect();
    const k = e.target.closest(".msbot-boundary")?.dataset.k;
    if (k === undefined) {
      const step = Math.min(Math.max(stepOf(e.clientX - rect.left, st.n, rect.width), 0), st.n - 1);
      W.send({ cmd: "seek", step });
      return;
    }
    e.preventDefault();
    const h = e.target.closest(".msbot-boundary");
    h.setPointerCapture(e.pointerId);
    const tip = document.createElement("div");
    tip.style.cssText = "position:absolute;top:14px;padding:1px 5px;background:#111;color:#fff;font:11px sans-serif;" +
      "border-radius:3px;white-space:nowrap;z-index:6;pointer-events:none";
    over.appendChild(tip);
    drag = { k: +k, h, tip, step: st.b[+k] };
    const move = (ev) => {
      const lo = +k > 0 ? st.b[+k - 1] : 0, hi = +k < st.b.length - 1 ? st.b[+k + 1] : st.n;
      const s = Math.min(Math.max(Math.round(((ev.clientX - rect.left) / rect.width) * st.n), lo), hi);
      drag.step = s;
      h.style.left = `${xOf(s - 0.5, st.n, rect.width) - 7}px`;
      tip.style.left = `${xOf(s - 0.5, st.n, rect.width) + 8}px`;
      tip.textContent = `${st.names[+k + 1] || "next stage"} from step ${s}`;
    };
    move(e);
    const up = () => {
      h.removeEventListener("pointermove", move);
      h.removeEventListener("pointerup", up);
      h.removeEventListener("pointercancel", up);
      tip.remove();
      const d = drag;
      drag = null;
      if (d.step !== st.b[d.k]) W.send({ cmd: "move", k: d.k, step: d.step });
      else sync();
    };
    h.addEventListener("pointermove", move);
    h.addEventListener("pointerup", up);
    h.addEventListener("pointercancel", up);
  }

  // ---- the window's size, for the panels' layout
  let sized = null;
  function size() {
    const s = `${window.innerWidth}x${window.innerHeight}`;
    if ((s !== sized || W.nonce !== nonceNow()) && W.send({ cmd: "size", w: window.innerWidth, h: window.innerHeight }))
      sized = s;
  }
  window.addEventListener("resize", () => { sized = null; setTimeout(size, 150); });

  let queued = false;
  new MutationObserver(() => {
    if (queued) return;
    queued = true;
    requestAnimationFrame(() => {
      queued = false;
      sync();
      if (sized === null || W.nonce !== nonceNow()) size();
    });
  }).observe(document.body, { subtree: true, childList: true, attributes: true,
                              attributeFilter: ["data-boundaries", "data-steps", "style"] });
  sync();
  size();
})();
