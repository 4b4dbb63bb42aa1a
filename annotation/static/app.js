// nli-coach annotation app: plain JS, no framework, no network beyond this server.
"use strict";

const $ = (id) => document.getElementById(id);
const S = {
  config: null, annotator: null, order: null, queue: [], idx: 0, item: null,
  keyToLabel: {}, labelToKey: {}, names: {}, busy: false, view: "annotate",
  team: false, csrf: null, // team mode: the login cookie is HttpOnly; writes carry the csrf value as a header
};
window.nliState = S; // for tests and the curious

function uid() {
  return (crypto.randomUUID ? crypto.randomUUID() : String(Date.now()) + Math.random()).replace(/-/g, "");
}

async function api(path, body, retried) {
  const opts = body === undefined ? {} : {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
  };
  if (body !== undefined && S.csrf) opts.headers["X-CSRF-Token"] = S.csrf;
  const r = await fetch(path, opts);
  let data = null;
  try { data = await r.json(); } catch (e) { data = { error: r.statusText }; }
  if (r.status === 401 && S.team && !retried && path !== "/api/login") {
    await askToken(data && data.error); // logged out meanwhile (token replaced or removed): log in again, then retry once
    return api(path, body, true);
  }
  if (!r.ok) throw new Error((data && data.error) || `HTTP ${r.status}`);
  return data;
}

function toast(msg, bad) {
  const t = $("toast");
  t.textContent = msg;
  t.className = "toast" + (bad ? " bad" : "");
  t.hidden = false;
  clearTimeout(toast._t);
  toast._t = setTimeout(() => { t.hidden = true; }, bad ? 6000 : 1800);
}

function saved(msg) { $("saved").textContent = msg; }

// ---------------------------------------------------------------- annotator identity
function askName() {
  const d = $("name-dialog");
  $("name-input").value = S.annotator || "";
  d.showModal();
  return new Promise((resolve) => {
    $("name-form").onsubmit = (ev) => {
      const v = $("name-input").value.trim();
      if (!v) { ev.preventDefault(); return; }
      S.annotator = v;
      localStorage.setItem("nli.annotator", v);
      $("annotator-name").textContent = v;
      resolve(v);
    };
  });
}

// ---------------------------------------------------------------- team mode: log in with a token
async function login(token) {
  const r = await api("/api/login", { token });
  S.annotator = r.annotator;
  S.csrf = r.csrf;
  S.role = r.role; // annotator | adjudicator: only an adjudicator's gold labels are accepted
  $("annotator-name").textContent = r.annotator;
  return r;
}

function askToken(why) {
  const d = $("login-dialog");
  $("login-error").textContent = why || "";
  $("login-error").hidden = !why;
  d.oncancel = (ev) => ev.preventDefault(); // Esc: nothing works without a login, so the box stays
  if (!d.open) d.showModal();
  $("login-token").focus();
  return new Promise((resolve) => {
    $("login-form").onsubmit = async (ev) => {
      ev.preventDefault();
      const v = $("login-token").value.trim();
      if (!v) return;
      try {
        await login(v);
        $("login-token").value = "";
        d.close();
        resolve(S.annotator);
      } catch (e) {
        $("login-error").textContent = e.message;
        $("login-error").hidden = false;
      }
    };
  });
}

async function startTeam(sess) {
  S.team = true;
  document.body.classList.add("team");
  $("change-name").textContent = "log out";
  // a link "...#token=TOKEN" logs in once: the token is sent to /api/login and leaves the address bar at once
  const m = location.hash.match(/(?:^#|&)token=([^&]+)/);
  if (m) {
    history.replaceState(null, "", location.pathname + location.search);
    try { await login(decodeURIComponent(m[1])); return; } catch (e) { await askToken(e.message); return; }
  }
  if (sess.annotator) { S.annotator = sess.annotator; S.csrf = sess.csrf; S.role = sess.role; return; }
  await askToken();
}

// a token link opened while the page is already open (only the fragment changes, nothing reloads)
window.addEventListener("hashchange", async () => {
  const m = S.team && location.hash.match(/(?:^#|&)token=([^&]+)/);
  if (!m) return;
  history.replaceState(null, "", location.pathname + location.search);
  try { await login(decodeURIComponent(m[1])); location.reload(); } catch (e) { toast(e.message, true); }
});

async function logout() {
  await api("/api/logout", {});
  S.annotator = null; S.csrf = null;
  $("annotator-name").textContent = "?";
  await askToken();
  location.reload();
}

// ---------------------------------------------------------------- building the label buttons
function buildLabels() {
  const box = $("labels");
  box.innerHTML = "";
  for (const t of S.config.taxonomy.types) {
    const g = document.createElement("div");
    g.className = "label-group type-" + t.id;
    const h = document.createElement("div");
    h.className = "group-name";
    h.textContent = t.name;
    h.title = t.description;
    g.appendChild(h);
    const row = document.createElement("div");
    row.className = "group-buttons";
    for (const s of t.subtypes) {
      S.keyToLabel[s.key] = s.id;
      S.labelToKey[s.id] = s.key;
      S.names[s.id] = s.name;
      const b = document.createElement("button");
      b.className = "label-btn";
      b.dataset.label = s.id;
      b.setAttribute("aria-pressed", "false");
      b.title = s.description + (s.implementation ? "  [" + s.implementation + "]" : "") +
        (s.examples.length ? "\ne.g. " + s.examples.join(" / ") : "");
      b.innerHTML = `<kbd>${s.key}</kbd><span>${escapeHtml(s.name)}</span>`;
      b.onclick = () => toggleLabel(s.id);
      row.appendChild(b);
    }
    g.appendChild(row);
    box.appendChild(g);
  }
}

function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

// ---------------------------------------------------------------- queue and items
async function loadQueue() {
  const q = await api(`/api/queue?annotator=${encodeURIComponent(S.annotator)}&order=${encodeURIComponent(S.order)}`);
  S.queue = q.items;
  showProgress(q.progress);
  return q;
}

function showProgress(p) {
  const done = p.labeled + p.skipped;
  $("progress-bar").style.width = (p.total ? (100 * done / p.total) : 0) + "%";
  $("progress-text").textContent = `${p.labeled}/${p.total} labeled · ${p.skipped} skipped`;
  $("progress-text").title = `${p.remaining} to go; ${p.labeled_by_anyone} labeled by anyone; annotators: ${p.annotators.join(", ")}`;
}

function itemFromHash() {
  const m = location.hash.match(/item=([^&]+)/);
  return m ? decodeURIComponent(m[1]) : null;
}

async function openItem(itemId) {
  const i = S.queue.findIndex((r) => r.item_id === itemId);
  if (i < 0) { toast(`no item ${itemId}`, true); return; }
  S.idx = i;
  const item = await api(`/api/items/${encodeURIComponent(itemId)}?annotator=${encodeURIComponent(S.annotator)}`);
  history.replaceState(null, "", "#item=" + encodeURIComponent(itemId));
  renderItem(item, true);
}

function renderItem(item, fresh) {
  S.item = item;
  $("item-pos").textContent = `${S.idx + 1} / ${S.queue.length}`;
  $("item-id").textContent = item.item_id;
  const mine = item.mine;
  const st = $("item-status");
  st.textContent = mine ? mine.status : "to do";
  st.className = "status " + (mine ? mine.status : "todo");
  if (fresh) {
    $("transcript").value = item.text;
    $("note").value = mine ? mine.note : "";
    setMedia(item);
  }
  $("save-transcript").disabled = true;
  $("original").textContent = item.transcript_version ? `original STT: “${item.original_text}”` : "";
  const sel = new Set(mine && mine.status === "labeled" ? mine.labels : []);
  for (const b of document.querySelectorAll(".label-btn")) {
    const on = sel.has(b.dataset.label);
    b.classList.toggle("selected", on);
    b.setAttribute("aria-pressed", on ? "true" : "false");
    b.classList.toggle("suggested", !!(item.suggestion && item.suggestion.labels.includes(b.dataset.label)));
  }
  const sug = $("suggestion");
  const model = S.config.model;
  if (item.suggestion && item.suggestion.labels.length) {
    const c = item.suggestion.confidence;
    const names = item.suggestion.labels.map((l) => S.names[l] || l).join(" + ");
    sug.className = "suggestion has";
    sug.innerHTML = `Model suggests <b>${escapeHtml(names)}</b>` +
      (c == null ? "" : ` <span class="conf" title="classifier confidence">${Math.round(100 * c)}%</span>`) +
      ` <button id="accept" class="btn small">accept <kbd>${commandKey("accept model suggestion")}</kbd></button>`;
    $("accept").onclick = acceptSuggestion;
  } else if (item.suggestion) {
    sug.className = "suggestion";
    sug.textContent = `Model abstains (confidence ${Math.round(100 * (item.suggestion.confidence || 0))}%)`;
  } else {
    sug.className = "suggestion off";
    sug.textContent = "No model suggestion: " + (item.model_status || model.status || "off");
  }
  const q = S.queue[S.idx];
  if (q) q.status = mine ? mine.status : "todo";
}

function setMedia(item) {
  const img = $("thumb"), vid = $("clip"), au = $("audio");
  img.hidden = !item.image_url;
  if (item.image_url) img.src = item.image_url; else img.removeAttribute("src");
  // the reaction frame is the main picture; the clip around the utterance is one click away
  S.showClip = !item.image_url && !!item.video_url;
  if (item.video_url) vid.src = item.video_url; else vid.removeAttribute("src");
  $("clip-toggle").hidden = !(item.image_url && item.video_url);
  showClip(S.showClip);
  $("no-frame").hidden = !!(item.image_url || item.video_url);
  if (item.audio_url) { au.src = item.audio_url; au.hidden = false; } else { au.removeAttribute("src"); au.hidden = true; }
  $("no-audio").hidden = !!item.audio_url;
  $("play").disabled = $("replay").disabled = !item.audio_url;
  const meta = [];
  const add = (k, v) => { if (v !== null && v !== undefined && v !== "") meta.push(`<dt>${k}</dt><dd>${escapeHtml(v)}</dd>`); };
  add("session", item.session_id);
  add("participant", item.participant_id);
  add("training level", item.training_level);
  if (item.start_s != null) add("time", `${item.start_s.toFixed(2)}–${(item.end_s ?? item.start_s).toFixed(2)} s`);
  if (item.reaction_frame >= 0) add("reaction frame", item.reaction_frame);
  if (item.avg_confidence != null) add("STT confidence", item.avg_confidence.toFixed(2));
  if (item.n_other_annotators) add("other annotators", item.n_other_annotators);
  $("meta").innerHTML = meta.join("");
}

function showClip(on) {
  const item = S.item;
  S.showClip = on;
  $("clip").hidden = !(on && item.video_url);
  $("thumb").hidden = !item.image_url || (on && !!item.video_url);
  $("clip-toggle").textContent = on ? "Frame" : "Clip";
  if (!on) $("clip").pause();
}

function currentLabels() {
  const m = S.item && S.item.mine;
  return m && m.status === "labeled" ? m.labels.slice() : [];
}

function ordered(labels) {
  const order = S.config.taxonomy.label_names;
  return labels.slice().sort((a, b) => order.indexOf(a) - order.indexOf(b));
}

// Every user action runs in order, one at a time: fast typing ("2" then "e") never loses a click,
// and "label then next" saves before it moves.
S.chain = Promise.resolve();
function act(fn) {
  S.chain = S.chain.then(fn).catch((e) => toast(e.message, true));
  return S.chain;
}

async function send(path, body, what) {
  try {
    const r = await api(path, { ...body, annotator: S.annotator, event_id: uid() });
    if (r.item) renderItem(r.item, false);
    if (r.progress) showProgress(r.progress);
    saved(what);
    return r;
  } catch (e) {
    toast(e.message, true);
    return null;
  }
}

function toggleLabel(id) {
  return act(async () => {
    if (!S.item) return;
    const cur = currentLabels();
    const i = cur.indexOf(id);
    if (i >= 0) cur.splice(i, 1); else cur.push(id);
    const labels = ordered(cur);
    await send(`/api/items/${encodeURIComponent(S.item.item_id)}/label`, { labels, note: $("note").value || null },
      labels.length ? "saved: " + labels.map((l) => S.names[l]).join(" + ") : "label cleared");
  });
}

function acceptSuggestion() { return act(acceptSuggestionNow); }
async function acceptSuggestionNow() {
  if (!S.item || !S.item.suggestion || !S.item.suggestion.labels.length) return;
  const labels = ordered(S.item.suggestion.labels);
  await send(`/api/items/${encodeURIComponent(S.item.item_id)}/label`, { labels, note: $("note").value || null },
    "saved (model's suggestion): " + labels.map((l) => S.names[l]).join(" + "));
}

function skipItem() {
  return act(async () => {
    if (!S.item) return;
    const r = await send(`/api/items/${encodeURIComponent(S.item.item_id)}/skip`, { note: $("note").value || null }, "skipped");
    if (r) await moveNow(1);
  });
}

function saveNote() { return act(saveNoteNow); }
async function saveNoteNow() {
  if (!S.item || !S.item.mine) return; // a note on an unlabeled item goes with its first label
  const m = S.item.mine;
  if (($("note").value || "") === (m.note || "")) return;
  const path = m.status === "labeled" ? "label" : "skip";
  const body = m.status === "labeled" ? { labels: m.labels, note: $("note").value || null } : { note: $("note").value || null };
  await send(`/api/items/${encodeURIComponent(S.item.item_id)}/${path}`, body, "note saved");
}

function saveTranscript() { return act(saveTranscriptNow); }
async function saveTranscriptNow() {
  if (!S.item) return;
  const text = $("transcript").value.trim();
  if (!text || text === S.item.text) return;
  const r = await send(`/api/items/${encodeURIComponent(S.item.item_id)}/transcript`,
    { text, base_version: S.item.transcript_version }, "transcript saved (original kept)");
  if (r) { $("transcript").value = r.item.text; renderItem(r.item, false); }
}

function undo() { return act(undoNow); }
async function undoNow() {
  try {
    const r = await api("/api/undo", { annotator: S.annotator, scope: "annotate", event_id: uid() });
    if (!r.item_id) { toast("nothing to undo"); return; }
    showProgress(r.progress);
    saved("undone");
    await openItem(r.item_id);
  } catch (e) { toast(e.message, true); }
}

function move(step) { return act(() => moveNow(step)); }
async function moveNow(step) {
  if (!S.queue.length) return;
  const n = S.idx + step;
  if (n < 0 || n >= S.queue.length) { toast(step > 0 ? "last item: all done? see the progress bar" : "first item"); return; }
  await openItem(S.queue[n].item_id);
}

async function playAudio(fromStart) {
  const au = $("audio");
  if (!au.src) return;
  if (fromStart || au.ended) au.currentTime = 0;
  try {
    if (!au.paused && !fromStart) { au.pause(); return; }
    await au.play();
  } catch (e) { toast("cannot play audio: " + e.message, true); }
  const vid = $("clip");
  if (!vid.hidden && vid.src) { try { await vid.play(); } catch (e) { /* muted clip is best effort */ } }
}

// ---------------------------------------------------------------- keyboard
function commandKey(action) {  // the taxonomy's [keys] commands, as /api/config serves them
  const keys = S.config.taxonomy.reserved_keys;
  return Object.keys(keys).find((k) => keys[k] === action) || "";
}

function onKey(ev) {
  const tag = (ev.target.tagName || "").toLowerCase();
  if (tag === "textarea" || tag === "input" || tag === "select") {
    if (ev.key === "Escape") ev.target.blur();
    if (ev.key === "Enter" && ev.target.id === "transcript" && !ev.shiftKey) { ev.preventDefault(); saveTranscript(); ev.target.blur(); }
    return;
  }
  if ($("name-dialog").open || $("login-dialog").open || S.view !== "annotate") return;
  if (ev.ctrlKey || ev.metaKey || ev.altKey) {
    if ((ev.ctrlKey || ev.metaKey) && ev.key === "z") { ev.preventDefault(); undo(); }
    return;
  }
  const k = ev.key.toLowerCase();
  if (S.keyToLabel[k]) { ev.preventDefault(); toggleLabel(S.keyToLabel[k]); return; }
  switch (ev.key) {
    case " ": ev.preventDefault(); playAudio(false); return;
    case "Enter": case "ArrowRight": ev.preventDefault(); move(1); return;
    case "ArrowLeft": ev.preventDefault(); move(-1); return;
  }
  // the page's own keys come from the taxonomy's [keys] commands (/api/config), like the label keys
  switch (S.config.taxonomy.reserved_keys[k]) {
    case "skip": skipItem(); break;
    case "undo": undo(); break;
    case "accept model suggestion": acceptSuggestion(); break;
    case "note": ev.preventDefault(); $("note").focus(); break;
    case "edit transcript": ev.preventDefault(); $("transcript").focus(); break;
  }
}

// ---------------------------------------------------------------- adjudication and agreement
async function showView(v) {
  S.view = v;
  for (const b of document.querySelectorAll(".tab")) b.classList.toggle("active", b.dataset.view === v);
  for (const name of ["annotate", "adjudicate", "agreement"]) $("view-" + name).hidden = name !== v;
  if (v === "adjudicate") await loadDisagreements();
  if (v === "agreement") await loadAgreement();
}

async function loadDisagreements() {
  const r = await api("/api/disagreements");
  $("dis-count").textContent = `(${r.items.length})`;
  const list = $("dis-list");
  list.innerHTML = r.items.length ? "" : `<p class="muted">No disagreements: every item labeled by several people got the same labels.</p>`;
  for (const d of r.items) {
    const card = document.createElement("div");
    card.className = "dis";
    card.dataset.item = d.item_id;
    const who = Object.entries(d.labels).map(([a, ls]) =>
      `<li><b>${escapeHtml(a)}</b>: ${ls.map((l) => escapeHtml(S.names[l] || l)).join(" + ")}` +
      (d.notes[a] ? ` <i class="muted">“${escapeHtml(d.notes[a])}”</i>` : "") + `</li>`).join("");
    const chosen = new Set(d.gold || []);
    const buttons = S.config.taxonomy.label_names.map((l) =>
      `<button class="label-btn small ${chosen.has(l) ? "selected" : ""}" data-label="${l}">${escapeHtml(S.names[l])}</button>`).join("");
    card.innerHTML = `<div class="dis-head"><code>${escapeHtml(d.item_id)}</code> “${escapeHtml(d.text)}”` +
      (d.audio_url ? ` <audio controls preload="none" src="${d.audio_url}"></audio>` : "") + `</div>` +
      `<ul>${who}</ul><div class="gold-row">${buttons}</div>` +
      `<div class="row"><button class="btn primary small save-gold">Save gold</button> <span class="gold-status muted">` +
      goldText(d.gold, d.adjudicator, (d.pending || []).map((p) => `${escapeHtml(p.adjudicator)}: ${escapeHtml(p.why)}`).join("; ")) +
      `</span></div>`;
    for (const b of card.querySelectorAll(".gold-row .label-btn")) b.onclick = () => b.classList.toggle("selected");
    card.querySelector(".save-gold").onclick = async () => {
      const labels = [...card.querySelectorAll(".gold-row .selected")].map((b) => b.dataset.label);
      try {
        const r = await api(`/api/items/${encodeURIComponent(d.item_id)}/adjudicate`, { annotator: S.annotator, labels: ordered(labels), event_id: uid() });
        card.querySelector(".gold-status").innerHTML = goldText(r.gold, r.adjudicators.join(", "), r.pending ? escapeHtml(r.pending) : "");
        toast(r.pending ? "recorded, not gold yet: " + r.pending : "gold label saved", !!r.pending);
      } catch (e) { toast(e.message, true); }
    };
    list.appendChild(card);
  }
}

// the gold label (valid adjudications only) and why any other adjudication does not count yet
function goldText(gold, by, pending) {
  const g = gold ? `gold: ${gold.map((l) => escapeHtml(S.names[l] || l)).join(" + ")} (by ${escapeHtml(by)})` : "not adjudicated";
  return g + (pending ? ` <span class="pending">pending: ${pending}</span>` : "");
}

function fmt(x) { return x === null || x === undefined ? "n/a" : (typeof x === "number" ? x.toFixed(3) : String(x)); }

async function loadAgreement() {
  const r = await api("/api/agreement");
  const o = r.overall;
  const pairs = r.pairwise.map((p) => `<tr><td>${escapeHtml(p.annotators.join(" / "))}</td><td>${p.n_items}</td>` +
    `<td class="kappa">${fmt(p.cohen_kappa)}</td><td class="pct">${fmt(p.percent_agreement)}</td></tr>`).join("");
  const model = r.model_vs_human.map((m) => `<tr><td>${escapeHtml(m.annotator)}</td><td>${m.n_items}</td><td>${fmt(m.accuracy)}</td><td>${fmt(m.cohen_kappa)}</td></tr>`).join("");
  $("agreement-body").className = "";
  $("agreement-body").innerHTML =
    `<p>${r.n_items_labeled} items labeled · ${o.n_items_multi_annotated} by two or more people · ${r.n_disagreements} disagreements · ${r.n_gold} gold</p>` +
    `<table class="tbl" id="overall"><tr><th>Fleiss' kappa</th><th>Krippendorff's alpha</th><th>all agree</th></tr>` +
    `<tr><td id="fleiss">${fmt(o.fleiss_kappa)}</td><td id="alpha">${fmt(o.krippendorff_alpha)}</td><td id="all-agree">${fmt(o.percent_agreement)}</td></tr></table>` +
    `<h3>Cohen's kappa per pair</h3><table class="tbl" id="pairs"><tr><th>annotators</th><th>items</th><th>kappa</th><th>agreement</th></tr>${pairs || "<tr><td colspan=4 class='muted'>needs two annotators on the same items</td></tr>"}</table>` +
    `<h3>Model vs people</h3><table class="tbl"><tr><th>annotator</th><th>items</th><th>accuracy</th><th>kappa</th></tr>${model || "<tr><td colspan=4 class='muted'>no suggestions recorded</td></tr>"}</table>`;
}

// ---------------------------------------------------------------- start
async function main() {
  const sess = await api("/api/session");
  if (sess.team) await startTeam(sess);
  S.config = await api("/api/config");
  for (const el of document.querySelectorAll("kbd[data-command]")) el.textContent = commandKey(el.dataset.command);
  $("dataset-name").textContent = S.config.dataset;
  $("dataset-name").title = `${S.config.n_items} utterances`;
  const sel = $("order");
  for (const o of S.config.orders) {
    const opt = document.createElement("option");
    opt.value = o; opt.textContent = o.replace("-", " ") + (o === "least-confident" ? " first" : "");
    sel.appendChild(opt);
  }
  S.order = localStorage.getItem("nli.order") || S.config.default_order;
  if (!S.config.orders.includes(S.order)) S.order = S.config.default_order;
  sel.value = S.order;
  buildLabels();
  if (!S.team) { // single user: any name, remembered by this browser
    S.annotator = localStorage.getItem("nli.annotator");
    if (!S.annotator) await askName();
  }
  $("annotator-name").textContent = S.annotator;

  document.addEventListener("keydown", onKey);
  $("play").onclick = () => playAudio(false);
  $("clip-toggle").onclick = () => showClip(!S.showClip);
  $("replay").onclick = () => playAudio(true);
  $("prev").onclick = () => move(-1);
  $("next").onclick = $("next-big").onclick = () => move(1);
  $("skip").onclick = skipItem;
  $("undo").onclick = undo;
  $("note").addEventListener("change", saveNote);
  $("transcript").addEventListener("input", () => { $("save-transcript").disabled = $("transcript").value.trim() === S.item.text; });
  $("save-transcript").onclick = saveTranscript;
  for (const b of document.querySelectorAll(".tab")) b.onclick = () => showView(b.dataset.view);
  sel.onchange = async () => {
    S.order = sel.value; localStorage.setItem("nli.order", S.order);
    const q = await loadQueue(); await openItem(q.resume);
  };
  $("change-name").onclick = async () => {
    if (S.team) { await logout(); return; } // team mode: the token says who you are
    await askName();
    const q = await loadQueue();
    await openItem(q.resume);
    if (S.view !== "annotate") await showView(S.view);
  };
  const q = await loadQueue();
  const want = itemFromHash();
  await openItem(want && S.queue.some((r) => r.item_id === want) ? want : q.resume);
  document.body.dataset.ready = "1";
}

main().catch((e) => toast("cannot start: " + e.message, true));
