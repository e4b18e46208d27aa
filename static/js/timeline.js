/* Episode-timeline mode: mark where each phase starts on an episode's sampled frames, then save one vote for
 * every sampled frame of each labelled segment in a single request.
 *
 * Model: `starts` maps a position in the episode's sampled frames to the label that begins there (null: no label);
 * position 0 is always a start. A segment runs from one start to the frame before the next start.
 */
(function () {
  "use strict";
  const { api, el, toast, fmt, labelColor } = DASIP;
  const page = DASIP.pageData();
  const P = encodeURIComponent(page.project);
  const $ = (id) => document.getElementById(id);
  const app = $("tm-app");

  const state = {
    labels: [], letterIndex: {}, keyMap: {},
    episodes: [],        // [{id, name, n_frames, my_votes}]
    episode: null,       // {id, name, length, frames: [{id, index, imageUrl, mine}]}
    starts: new Map([[0, null]]),
    cursor: 0,
    openedAt: Date.now(),
    saved: false,
    busy: false,
  };

  // ---- adapters: the API's fields (app/schemas/episodes.py, projects.py) ----
  function normEpisodeFrames(raw) {
    return raw.frames.map((f) => ({
      id: f.id,
      index: f.index,
      imageUrl: f.image_url,
      mine: f.my_vote,
      // All k votes cast by others: a timeline segment cannot add this annotator's vote here.
      full: f.full && !f.my_vote,
    }));  // in step order
  }
  function normEpisodeRow(e) {
    return { id: e.id, name: e.name, nFrames: e.frames, myVotes: e.my_votes,
      votes: e.votes, votesNeeded: e.votes_needed };
  }
  // Votes per minute by mode from GET /api/projects/{p}: "votes_per_minute" (every person in the project, active
  // time only) and "progress.votes_per_minute" (the caller's own).
  function ratesFrom(r) {
    return r ? { frame: r.frame, timeline: r.timeline } : null;
  }

  // ---- segments ----
  function segments() {
    const n = state.episode ? state.episode.frames.length : 0;
    const keys = [...state.starts.keys()].filter((k) => k < n).sort((a, b) => a - b);
    const out = [];
    keys.forEach((k, i) => {
      const end = i + 1 < keys.length ? keys[i + 1] - 1 : n - 1;
      const label = state.starts.get(k);
      const last = out[out.length - 1];
      if (last && last.label === label) last.end = end;
      else out.push({ start: k, end: end, label: label });
    });
    return out;
  }
  function segmentAt(pos) { return segments().find((s) => s.start <= pos && pos <= s.end) || null; }
  function normalizeStarts() {
    // Drop starts that repeat the label before them, so boundaries are only where the label changes.
    const segs = segments();
    state.starts = new Map(segs.map((s) => [s.start, s.label]));
    if (!state.starts.has(0)) state.starts.set(0, null);
  }

  function mark(label) {
    if (!state.episode || !state.episode.frames.length) return;
    $("submit-result").hidden = true;
    state.starts.set(state.cursor, label);
    normalizeStarts();
    state.saved = false;
    // Jump ahead a little so the next key press usually lands on the next phase's start.
    render();
  }
  function removeBoundary() {
    const seg = segmentAt(state.cursor);
    if (!seg) return;
    if (seg.start === 0) state.starts.set(0, null);
    else state.starts.delete(seg.start);
    normalizeStarts();
    state.saved = false;
    render();
  }
  function fromMyVotes() {
    if (!state.episode) return;
    state.starts = new Map([[0, null]]);
    state.episode.frames.forEach((f, i) => { state.starts.set(i, f.mine || null); });
    normalizeStarts();
    state.saved = false;
    render();
  }

  // ---- rendering ----
  function chip(letter) {
    const i = letter === "unsure" ? -1 : state.letterIndex[letter];
    return el("span", { class: "chip", style: { "--chip": labelColor(i === undefined ? -1 : i) }, text: letter === "unsure" ? "?" : (letter || "–") });
  }
  function colorOf(letter) {
    if (!letter) return "var(--label-none)";
    const i = letter === "unsure" ? -1 : state.letterIndex[letter];
    return labelColor(i === undefined ? -1 : i);
  }
  function labelName(letter) {
    if (letter === "unsure") return "Unsure";
    const l = state.labels[state.letterIndex[letter]];
    return l ? (l.name || l.letter) : "no label";
  }

  function renderLabels() {
    const box = $("labels");
    box.replaceChildren();
    state.labels.forEach((l, i) => {
      box.appendChild(el("button", {
        type: "button", class: "label-btn compact", "data-label": l.letter, style: { "--chip": labelColor(i) },
        title: l.description || l.name, onclick: () => mark(l.letter),
      }, el("span", { class: "key", text: l.letter }),
      el("span", { class: "name", text: (l.name || l.letter) + " starts here" }),
      el("span", { class: "desc", text: l.description || "" })));
    });
  }

  function renderScrubber() {
    const box = $("scrubber");
    box.replaceChildren();
    const frames = state.episode.frames;
    const segs = segments();
    const labelAt = new Array(frames.length).fill(null);
    segs.forEach((s) => { for (let i = s.start; i <= s.end; i++) labelAt[i] = s.label; });
    frames.forEach((f, i) => {
      const isStart = i > 0 && segs.some((s) => s.start === i);
      box.appendChild(el("button", {
        type: "button", class: "sframe" + (i === state.cursor ? " cursor" : "") + (isStart ? " boundary" : "") + (f.full ? " full" : ""),
        "data-pos": i, "data-start": isStart ? (labelAt[i] === "unsure" ? "?" : labelAt[i] || "–") : null,
        title: "step " + f.index + " · segment: " + labelName(labelAt[i]) + (f.mine ? " · your earlier vote: " + labelName(f.mine) : "") +
          (f.full ? " · has all its votes already (yours would not count)" : ""),
        onclick: () => { state.cursor = i; render(); },
      },
      el("img", { src: f.imageUrl, alt: "step " + f.index, loading: "lazy", decoding: "async" }),
      el("div", { class: "seg", style: { background: colorOf(labelAt[i]) } }),
      el("div", { class: "mine", style: { background: f.mine ? colorOf(f.mine) : "transparent" } }),
      el("span", { class: "idx", text: String(f.index) })));
    });
    // Scroll the strip only (scrollIntoView would scroll the whole page too).
    const cur = box.querySelector(".cursor");
    if (cur) {
      const left = cur.offsetLeft - box.offsetLeft;
      if (left < box.scrollLeft) box.scrollLeft = left - 8;
      else if (left + cur.offsetWidth > box.scrollLeft + box.clientWidth) box.scrollLeft = left + cur.offsetWidth - box.clientWidth + 8;
    }
    const mine = frames.filter((f) => f.mine).length;
    $("scrub-note").textContent = frames.length + " sampled frames · you voted " + mine;
  }

  function renderSegments() {
    const box = $("segments");
    box.replaceChildren();
    const frames = state.episode.frames;
    let votes = 0;
    segments().forEach((s) => {
      const n = s.end - s.start + 1;
      let open = 0;
      for (let i = s.start; i <= s.end; i++) if (!frames[i].full) open++;
      if (s.label) votes += open;
      box.appendChild(el("div", { class: "segment", "data-label": s.label || "" },
        chip(s.label),
        el("span", { text: labelName(s.label) }),
        el("span", { class: "range", text: "steps " + frames[s.start].index + "–" + frames[s.end].index + " · " + n + " frame" + (n === 1 ? "" : "s") + (open < n ? " (" + (n - open) + " full)" : "") }),
        el("button", { type: "button", class: "btn small ghost", text: "Go", onclick: () => { state.cursor = s.start; render(); } })));
    });
    const button = $("btn-submit");
    if (state.saved) {
      button.disabled = state.busy;
      button.firstChild.textContent = "Saved · next episode ";
      return;
    }
    button.disabled = votes === 0 || state.busy;
    button.firstChild.textContent = votes ? "Save " + votes + " vote" + (votes === 1 ? "" : "s") + " " : "Save votes ";
  }

  function renderCursor() {
    const f = state.episode.frames[state.cursor];
    const img = $("cursor-img");
    img.src = f.imageUrl;
    img.hidden = false;
    img.classList.add("pixelated");
    $("cursor-info").textContent = (state.episode.name || "episode") + " · step " + f.index + " · frame " + (state.cursor + 1) + " of " + state.episode.frames.length;
    $("cursor-info").hidden = false;
    const seg = segmentAt(state.cursor);
    const box = $("cursor-seg");
    box.replaceChildren(el("span", { text: "segment" }), chip(seg ? seg.label : null));
    box.hidden = false;
    // Preload the next thumbnails at full size: the browser has them when the cursor moves on.
    for (let d = 1; d <= 3; d++) {
      const g = state.episode.frames[state.cursor + d];
      if (g) new Image().src = g.imageUrl;
    }
  }

  function render() {
    if (!state.episode) return;
    renderScrubber();
    renderSegments();
    renderCursor();
    document.querySelectorAll(".label-btn").forEach((b) => {
      const seg = segmentAt(state.cursor);
      b.classList.toggle("selected", !!seg && seg.label === b.dataset.label);
    });
  }

  function renderEpisodePicker() {
    const sel = $("ep-select");
    sel.replaceChildren();
    state.episodes.forEach((e) => {
      const done = e.myVotes >= e.nFrames;
      sel.appendChild(el("option", { value: String(e.id), selected: state.episode && e.id === state.episode.id,
        text: e.name + " · you " + e.myVotes + "/" + e.nFrames + (done ? " ✓" : "") }));
    });
  }

  function showEmpty(title, text) {
    $("tm-empty-title").textContent = title;
    $("tm-empty-text").textContent = text;
    $("tm-empty").hidden = false;
    $("cursor-img").hidden = true;
    app.dataset.state = "empty";
  }

  // ---- loading and saving ----
  async function openEpisode(id) {
    try {
      const raw = await api("GET", "/api/episodes/" + encodeURIComponent(id));
      if (raw.project !== page.project) {
        showEmpty("Not an episode of this project", "Episode " + id + " belongs to project " + raw.project + ".");
        return;
      }
      state.episode = { id: raw.id, name: raw.name, length: raw.length, frames: normEpisodeFrames(raw) };
      state.starts = new Map([[0, null]]);
      state.cursor = 0;
      state.saved = false;
      state.openedAt = Date.now();
      $("submit-result").hidden = true;
      $("ep-title").textContent = state.episode.name || ("Episode " + id);
      const url = new URL(window.location.href);
      url.searchParams.set("episode", String(state.episode.id));
      history.replaceState(null, "", url.toString());
      renderEpisodePicker();
      if (!state.episode.frames.length) { showEmpty("No sampled frames", "This episode has no frames to label."); return; }
      $("tm-empty").hidden = true;
      app.dataset.state = "ready";
      render();
    } catch (err) {
      if (err.status !== 401) showEmpty("Cannot open episode " + id, err.message);
    }
  }

  function nextEpisodeId(step) {
    if (!state.episodes.length) return null;
    const at = state.episode ? state.episodes.findIndex((e) => e.id === state.episode.id) : -1;
    if (step < 0) return at > 0 ? state.episodes[at - 1].id : null;
    for (let i = at + 1; i < state.episodes.length; i++) {
      const e = state.episodes[i];
      // The next episode with frames that still need votes and that this annotator has not voted through.
      const needsVotes = e.votes === undefined || e.votesNeeded === undefined || e.votes < e.votesNeeded;
      if (needsVotes && (e.myVotes === undefined || e.myVotes < e.nFrames)) return e.id;
    }
    return at + 1 < state.episodes.length ? state.episodes[at + 1].id : null;
  }

  async function refreshEpisodes() {
    try {
      const raw = await api("GET", "/api/projects/" + P + "/episodes");
      state.episodes = (Array.isArray(raw) ? raw : raw.episodes || []).map(normEpisodeRow);
    } catch (err) {
      if (err.status !== 401) toast("Episode list unavailable: " + err.message, "error");
    }
    renderEpisodePicker();
  }

  async function submit() {
    if (state.busy || !state.episode) return;
    if (state.saved) { const id = nextEpisodeId(1); if (id !== null) openEpisode(id); return; }
    const frames = state.episode.frames;
    const segs = segments().filter((s) => s.label).map((s) => ({
      start: frames[s.start].index, end: frames[s.end].index, label: s.label,
    }));
    if (!segs.length) { toast("Mark at least one segment with a label first.", "warn"); return; }
    state.busy = true;
    renderSegments();
    const seconds = Math.max(1, (Date.now() - state.openedAt) / 1000);
    try {
      const res = await api("PUT", "/api/episodes/" + encodeURIComponent(state.episode.id) + "/timeline", { segments: segs });
      const cast = res.voted;
      const changed = res.changed;
      const full = Array.isArray(res.full) ? res.full.length : res.full;
      const parts = [];
      if (cast !== undefined) parts.push(fmt.int(cast) + " new votes");
      if (changed) parts.push(fmt.int(changed) + " changed");
      if (full) parts.push(fmt.int(full) + " frames already had all their votes");
      const n = (cast || 0) + (changed || 0);
      parts.push("in " + Math.round(seconds) + " s (" + fmt.fixed((60 * n) / seconds, 0) + " votes / min)");
      const box = $("submit-result");
      box.textContent = "Saved: " + parts.join(", ") + ". Enter opens the next episode.";
      box.hidden = false;
      toast("Saved " + fmt.int(n) + " votes.", "ok", 2000);
      state.saved = true;
      const fresh = await api("GET", "/api/episodes/" + encodeURIComponent(state.episode.id));
      state.episode.frames = normEpisodeFrames(fresh);
      await refreshEpisodes();
      loadRates();
    } catch (err) {
      if (err.status !== 401) toast("Not saved: " + err.message, "error");
    } finally {
      state.busy = false;
      render();
    }
  }

  async function loadRates() {
    try {
      const p = await api("GET", "/api/projects/" + P);
      const r = ratesFrom(p.votes_per_minute);
      if (r) {
        $("rate-timeline").textContent = fmt.fixed(r.timeline, 0);
        $("rate-frame").textContent = fmt.fixed(r.frame, 0);
        $("rate-note").textContent = r.frame && r.timeline
          ? "Timeline mode: " + fmt.fixed(r.timeline / r.frame, 1) + "× the votes per minute of frame-by-frame labelling (everyone's votes in this project, active time only)."
          : "Measured over everyone's votes in this project (active time only) once both modes have votes.";
      }
      const mine = ratesFrom(p.progress.votes_per_minute);
      if (mine && (mine.frame || mine.timeline)) {
        $("rate-mine").textContent = "You: " + fmt.fixed(mine.timeline, 0) + " votes / min in timeline mode, " +
          fmt.fixed(mine.frame, 0) + " frame by frame.";
        $("rate-mine").hidden = false;
      }
      return p;
    } catch (err) {
      return null;
    }
  }

  // ---- keys ----
  function move(delta) {
    if (!state.episode) return;
    state.cursor = Math.max(0, Math.min(state.episode.frames.length - 1, state.cursor + delta));
    render();
  }
  document.addEventListener("keydown", (ev) => {
    if (DASIP.isTyping(ev) || ev.ctrlKey || ev.metaKey || ev.altKey || !state.episode || !state.episode.frames.length) return;
    const k = ev.key;
    if (k === "ArrowRight") { ev.preventDefault(); move(ev.shiftKey ? 5 : 1); return; }
    if (k === "ArrowLeft") { ev.preventDefault(); move(ev.shiftKey ? -5 : -1); return; }
    if (k === "Home") { ev.preventDefault(); move(-1e9); return; }
    if (k === "End") { ev.preventDefault(); move(1e9); return; }
    if (k === "Enter") { ev.preventDefault(); submit(); return; }
    if (k === "x" || k === "X" || k === "Delete" || k === "Backspace") { ev.preventDefault(); removeBoundary(); return; }
    if (ev.repeat) return;
    const target = state.keyMap[k.toLowerCase()];
    if (target) { ev.preventDefault(); mark(target); }
  });
  document.addEventListener("mouseup", (ev) => { const b = ev.target.closest && ev.target.closest("button"); if (b) b.blur(); });
  $("btn-unsure").addEventListener("click", () => mark("unsure"));
  $("btn-remove").addEventListener("click", removeBoundary);
  $("btn-submit").addEventListener("click", submit);
  $("btn-clear").addEventListener("click", () => { state.starts = new Map([[0, null]]); state.saved = false; render(); });
  $("btn-mine").addEventListener("click", fromMyVotes);
  $("ep-select").addEventListener("change", (ev) => openEpisode(ev.target.value));
  $("ep-prev").addEventListener("click", () => { const id = nextEpisodeId(-1); if (id !== null) openEpisode(id); });
  $("ep-next").addEventListener("click", () => { const id = nextEpisodeId(1); if (id !== null) openEpisode(id); else toast("No later episode needs your votes.", "info"); });

  async function start() {
    const p = await loadRates();
    if (!p) { showEmpty("Cannot load the project", "Reload the page to try again."); return; }
    state.labels = (p.labels || []).map((l) => (typeof l === "string" ? { letter: l, name: l, description: "" } : l));
    state.letterIndex = {};
    state.keyMap = {};
    state.labels.forEach((l, i) => { state.letterIndex[l.letter] = i; state.keyMap[l.letter.toLowerCase()] = l.letter; });
    const unsureKey = state.keyMap.u ? "?" : "u";
    state.keyMap[unsureKey] = "unsure";
    $("unsure-key").textContent = unsureKey.toUpperCase();
    renderLabels();
    await refreshEpisodes();
    const wanted = page.episode;
    const id = wanted || nextEpisodeId(1);
    if (id === null || id === undefined) { showEmpty("No episodes yet", "Import a dataset into this project first."); return; }
    await openEpisode(id);
  }
  start();
})();
