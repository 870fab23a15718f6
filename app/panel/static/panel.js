// The operator's panel: renders the cell's status as the service pushes it; buttons send the ctl commands.
"use strict";
let csrf = null, loginRequired = false, loggedIn = false, last = null;
const $ = (id) => document.getElementById(id);

function render(s) {
  last = s;
  const st = $("state");
  st.textContent = s.state + (["running", "paused", "stopping"].includes(s.state) ? " · " + s.phase : "");
  st.className = "state " + s.state;
  $("waiting").textContent = s.waiting || (s.stopping ? "stopping" : "");
  $("clock").textContent = s.mode === "sim" ? "simulated cell" : "";
  const f = $("fault");
  f.hidden = !s.fault_advice;
  f.textContent = s.fault_advice || "";
  const ok = new Set(s.allowed || []);  // the service's own rules, as it would apply them now
  for (const b of document.querySelectorAll("#buttons button")) {
    b.disabled = !ok.has(b.dataset.cmd) || (loginRequired && !loggedIn);
  }
  renderTray(s.tray);
  $("hand").textContent = s.hand ? `in hand: cutting ${s.hand.track} → cell ${s.hand.cell + 1}` :
    (s.target_track != null ? `next target: cutting ${s.target_track}` : "");
  for (const scope of ["tray", "shift"]) {
    const fig = (s.figures || {})[scope] || {};
    for (const k of ["per_hour", "planted", "depth_ok_pct", "upright_pct", "missed_pct", "rejected"]) {
      const v = fig[k];
      let text = v == null ? "–" : (k.endsWith("pct") ? v.toFixed(1) + " %" : String(v));
      const why = Object.entries(k === "rejected" ? fig.rejected_by_reason || {} : {});
      if (why.length) text += " (" + why.map(([r, n]) => `${n} ${r}`).join(", ") + ")";  // the reasons in words
      $(`f-${scope}-${k}`).textContent = text;
    }
  }
  const ev = $("events");
  ev.replaceChildren(...(s.events || []).slice(-8).reverse().map((e) => {
    const li = document.createElement("li");
    li.className = `ev-${e.kind}`;
    li.textContent = `${e.at}  ${e.text}`;
    return li;
  }));
}

function renderTray(t) {
  const grid = $("tray");
  const cols = t.cols || 8;
  grid.style.gridTemplateColumns = `repeat(${cols}, 1fr)`;
  $("tray-title").textContent = `Tray ${t.id}: ${t.planted}/${t.cells} stuck`;
  const map = t.map || [];
  if (grid.children.length !== map.length) {
    grid.replaceChildren(...map.map((_, i) => {
      const d = document.createElement("div");
      d.id = `cell-${i}`;
      d.textContent = i + 1;
      return d;
    }));
  }
  map.forEach((state, i) => {
    grid.children[i].className = `c-${state}` + (i === t.next_cell ? " c-next" : "");
    grid.children[i].dataset.state = state;
  });
}

function toast(text) {
  const t = $("toast");
  t.textContent = text;
  t.hidden = !text;
  if (text) setTimeout(() => { if (t.textContent === text) t.hidden = true; }, 6000);
}

function ask(text) {
  return new Promise((resolve) => {
    $("confirm-text").textContent = text;
    $("confirm").hidden = false;
    const done = (v) => { $("confirm").hidden = true; resolve(v); };
    $("confirm-yes").onclick = () => done(true);
    $("confirm-no").onclick = () => done(false);
  });
}

async function command(cmd, confirmText) {
  if (confirmText && !(await ask(confirmText))) return;
  const send = () => fetch(`/api/command/${cmd}`, { method: "POST", headers: { "X-CSRF-Token": csrf || "" } });
  try {
    let r = await send();
    if (r.status === 401 || r.status === 403) {  // the service restarted since: a new session, then once more
      await session();
      if (!loginRequired || loggedIn) r = await send();
    }
    const body = await r.json();
    toast(body.ok ? "" : body.error);
  } catch (e) {
    toast(`the cell did not answer (${e})`);
  }
}

async function session() {
  const r = await fetch("/api/session");
  const s = await r.json();
  loginRequired = s.login_required; loggedIn = s.logged_in; csrf = s.csrf;
  $("login").hidden = !(loginRequired && !loggedIn);
  if (last) render(last);
}

function connect(delay) {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/events`);
  ws.onopen = () => { session().catch(() => {}); };  // a restarted service has forgotten our session
  ws.onmessage = (m) => { delay = 500; render(JSON.parse(m.data)); };
  ws.onclose = () => {
    $("state").textContent = "no connection to the cell";
    $("state").className = "state fault";
    setTimeout(() => connect(Math.min(delay * 2, 8000)), delay);
  };
}

for (const b of document.querySelectorAll("#buttons button")) {
  b.addEventListener("click", () => command(b.dataset.cmd, b.dataset.confirm));
}
$("login").addEventListener("submit", async (e) => {
  e.preventDefault();
  const r = await fetch("/api/login", { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ password: $("password").value }) });
  const body = await r.json();
  $("password").value = "";
  toast(body.ok ? "" : body.error);
  await session();
});
$("camera").addEventListener("error", () => setTimeout(() => { $("camera").src = "/api/camera.mjpg?" + Date.now(); }, 2000));
connect(500);
