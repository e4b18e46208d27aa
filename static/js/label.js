/* The labelling page: one frame at a time from the project's queue, keys for labels, no page reloads.
 *
 * Flow: GET project (label set, my progress) -> GET next -> show the frame; a key or a click casts the vote with
 * PUT .../vote?next=1, whose answer carries the next frame (leased in the vote's transaction: one round trip),
 * which replaces it. Undo (Backspace) takes back the last vote of this page and shows that frame again. The
 * filmstrip loads the neighbours' images, which are the frames the breadth-first queue usually hands out next,
 * so the next frame's image normally comes from the browser cache.
 */
(function () {
  "use strict";
  const { api, el, toast, fmt, labelColor } = DASIP;
  const page = DASIP.pageData();
  const P = encodeURIComponent(page.project);

  const $ = (id) => document.getElementById(id);
  const app = $("label-app");
  const img = $("frame-img");

  const state = {
    labels: [],          // [{letter, name, description}]
    letterIndex: {},     // "I" -> 0
    keyMap: {},          // "i" -> "I", "1" -> "I", "u" -> "unsure"
    current: null,       // normalized frame
    revisiting: false,   // the current frame was opened from the filmstrip / timeline, not handed out by the queue
    history: [],         // [{frame, previous, label}] votes cast on this page, newest last (for undo)
    episodes: new Map(), // episode id -> {frames: [{id, index, mine}], length, name}
    busy: false,
    doneToday: null,
    remaining: null,
    voteTimes: [],       // Date.now() of each vote on this page (for votes / min)
  };

  // ---- adapters: the one place that knows the API's field names ----
  // A frame of GET /api/projects/{p}/next or /api/frames/{id} (app/schemas/frames.py: FramePublic).
  function normFrame(raw) {
    return {
      id: raw.id,
      imageUrl: raw.image_url,
      episode: raw.episode.id,
      episodeName: raw.episode.name,
      index: raw.index,
      length: raw.episode.length,
      mine: raw.my_vote,
      suggestion: raw.suggestion || null, // a machine label (before the vote or only after it, per project)
      suggestionAfter: !!raw.suggestion_after_vote, // one is shown once this annotator has voted
      neighbours: raw.neighbours.map((n) => ({
        id: n.id, index: n.index, imageUrl: n.image_url, mine: n.my_vote, current: n.current,
      })),
    };
  }
  // ProgressPublic (app/schemas/projects.py).
  function applyProgress(p) {
    if (!p) return;
    state.doneToday = p.done_today;
    state.remaining = p.remaining;
  }

  // ---- rendering ----
  function setState(name) { app.dataset.state = name; }
  function showOnly(which) {
    if (which !== "frame") stopClip();
    $("stage-loading").hidden = which !== "loading";
    $("stage-done").hidden = which !== "done";
    $("stage-error").hidden = which !== "error";
    const frame = which === "frame";
    img.hidden = !frame;
    $("filmstrip").hidden = !frame;
    $("timeline").hidden = !frame;
    $("frame-info").hidden = !frame;
    if (!frame) $("frame-vote").hidden = true;
    setState(which);
  }

  function renderLabels() {
    const box = $("labels");
    box.replaceChildren();
    const compact = state.labels.length > 7;
    state.labels.forEach((l, i) => {
      box.appendChild(el("button", {
        type: "button", class: "label-btn" + (compact ? " compact" : ""), "data-label": l.letter,
        style: { "--chip": labelColor(i) }, title: l.description || l.name, onclick: () => vote(l.letter),
      },
      el("span", { class: "key", text: keyFor(l.letter) }),
      el("span", { class: "name", text: l.name ? l.name + " (" + l.letter + ")" : l.letter }),
      el("span", { class: "desc", text: l.description || "" })));
    });
    $("last-digit").textContent = String(Math.min(9, state.labels.length));
  }
  function keyFor(letter) {
    for (const [k, v] of Object.entries(state.keyMap)) if (v === letter && k.length === 1 && !/\d/.test(k)) return k.toUpperCase();
    return letter;
  }

  function renderProgress() {
    $("done-today").textContent = fmt.int(state.doneToday);
    $("remaining").textContent = fmt.int(state.remaining);
    const done = state.doneToday || 0;
    const rem = state.remaining || 0;
    $("progress-bar").style.width = (done + rem > 0 ? Math.round((100 * done) / (done + rem)) : 0) + "%";
    const now = Date.now();
    state.voteTimes = state.voteTimes.filter((t) => now - t < 5 * 60 * 1000);
    if (state.voteTimes.length >= 3) {
      const minutes = Math.max((now - state.voteTimes[0]) / 60000, 0.25);
      $("session-rate").textContent = fmt.fixed(state.voteTimes.length / minutes, 0);
    }
    $("btn-undo").disabled = state.history.length === 0 || state.busy;
  }

  function labelName(letter) {
    if (letter === "unsure") return "Unsure";
    const l = state.labels[state.letterIndex[letter]];
    return l ? l.name || l.letter : letter;
  }
  function chip(letter) {
    const i = letter === "unsure" ? -1 : state.letterIndex[letter];
    return el("span", { class: "chip", style: { "--chip": labelColor(i === undefined ? -1 : i) }, text: letter === "unsure" ? "?" : letter });
  }

  async function renderFrame(frame) {
    stopClip();
    state.current = frame;
    // Decode before swapping so the old frame never blinks to an empty box.
    const next = new Image();
    next.src = frame.imageUrl;
    try { await next.decode(); } catch (e) { /* the <img> shows the broken state itself */ }
    if (state.current !== frame) return;
    img.src = frame.imageUrl;
    img.dataset.frameId = String(frame.id);
    img.classList.toggle("pixelated", (next.naturalWidth || 0) > 0 && next.naturalWidth < 256);
    const ep = frame.episodeName || ("episode " + frame.episode);
    $("frame-info").textContent = ep + " · step " + frame.index + (frame.length ? " / " + frame.length : "") +
      (state.revisiting ? " · revisiting" : "");
    showOnly("frame");
    renderVoteBadge(frame);
    renderSuggestion(frame);
    renderFilmstrip(frame);
    renderTimeline(frame); // not awaited: a new episode's list must not hold up the next key press
  }

  // A revisited frame shows the annotator's current vote and highlights its button.
  function renderVoteBadge(frame) {
    const voteBox = $("frame-vote");
    if (frame.mine) {
      voteBox.replaceChildren(el("span", { text: "your vote" }), chip(frame.mine));
      voteBox.hidden = false;
    } else {
      voteBox.hidden = true;
    }
    document.querySelectorAll(".label-btn").forEach((b) => b.classList.toggle("selected", b.dataset.label === frame.mine));
  }

  // The machine suggestion, marked as a machine label (never a vote): the API sends it only when the project
  // shows it before the vote, or once this annotator has voted the frame.
  // Two sources: a classifier artifact, or the policy's difficulty signal (its confidence is the share of the
  // replayed inference seeds that agree with the label).
  function suggestionText(s) {
    const name = labelName(s.label);
    const label = "machine label " + s.label + (name !== s.label ? " · " + name : "");
    if (s.source === "difficulty") return label + " from the policy's difficulty signal (" + fmt.pct(s.confidence, 0) + " of its seeds agree)";
    return label + " (" + fmt.pct(s.confidence, 0) + " sure)";
  }
  const SOURCE_TITLE = {
    artifact: "A classifier's label: not a vote, never counted in consensus",
    difficulty: "The policy's difficulty signal (the cheap and the costly triple played from this state): a machine label, not a vote, never counted in consensus",
  };
  function renderSuggestion(frame) {
    const box = $("frame-suggest");
    const s = frame.suggestion;
    box.hidden = !s;
    if (s) { box.title = SOURCE_TITLE[s.source] || SOURCE_TITLE.artifact; box.dataset.source = s.source; }
    box.replaceChildren(...(s ? [el("span", { text: "🤖" }), el("span", { text: suggestionText(s) })] : []));
    box.dataset.label = s ? s.label : "";
    document.querySelectorAll(".label-btn").forEach((b) => b.classList.toggle("machine-pick", !!s && b.dataset.label === s.label));
  }
  // After a vote: what the machine said about that frame (when the project shows it after the vote).
  function revealAfterVote(frame, letter) {
    api("GET", "/api/frames/" + encodeURIComponent(frame.id) + "/suggestion").then((res) => {
      const s = res && res.suggestion;
      if (!s) return;
      frame.suggestion = s;
      const box = $("last-suggest");
      box.textContent = "Last frame: you said " + labelName(letter) + "; " + suggestionText(s) + ".";
      box.dataset.frame = String(frame.id);
      box.hidden = false;
    }).catch(() => { /* optional */ });
  }

  function renderFilmstrip(frame) {
    const strip = $("filmstrip");
    strip.replaceChildren();
    // The server's window of sampled frames around this one, the current frame included.
    frame.neighbours.forEach((n) => {
      const mine = mineFor(frame.episode, n.id, n.mine);
      const b = el("button", {
        type: "button", class: "thumb" + (n.current ? " current" : ""),
        title: "step " + n.index + (mine ? " · your vote " + mine : ""), "aria-label": "step " + n.index,
        onclick: () => { if (!n.current) revisit(n.id); },
      },
      el("img", { src: n.imageUrl, alt: "", loading: "eager", decoding: "async" }),
      el("span", { class: "idx", text: String(n.index) }),
      mine ? chip(mine) : null);
      strip.appendChild(b);
    });
    // Centre the current thumbnail by scrolling the strip only (scrollIntoView would move the page).
    const cur = strip.querySelector(".current");
    if (cur) strip.scrollLeft = cur.offsetLeft - strip.offsetLeft - (strip.clientWidth - cur.offsetWidth) / 2;
  }

  function mineFor(episode, frameId, fallback) {
    const ep = state.episodes.get(episode);
    if (ep) {
      const f = ep.frames.find((x) => x.id === frameId);
      if (f) return f.mine;
    }
    return fallback || null;
  }

  async function loadEpisode(episode, force) {
    if (!force && state.episodes.has(episode)) return state.episodes.get(episode);
    try {
      const raw = await api("GET", "/api/episodes/" + encodeURIComponent(episode));
      // EpisodePublic (app/schemas/episodes.py)
      const frames = raw.frames.map((f) => ({ id: f.id, index: f.index, mine: f.my_vote }));
      const ep = { frames: frames, length: raw.length, name: raw.name };
      state.episodes.set(episode, ep);
      return ep;
    } catch (err) {
      if (err.status !== 401) $("tl-title").textContent = "Episode timeline unavailable: " + err.message;
      return null;
    }
  }

  async function renderTimeline(frame) {
    const ep = await loadEpisode(frame.episode, false);
    if (!ep || state.current !== frame) return;
    const track = $("tl-track");
    track.replaceChildren();
    let voted = 0;
    ep.frames.forEach((f) => {
      if (f.id === frame.id && !frame.mine && f.mine) { frame.mine = f.mine; renderVoteBadge(frame); }
      const i = f.mine === "unsure" ? -1 : state.letterIndex[f.mine];
      if (f.mine) voted++;
      track.appendChild(el("button", {
        type: "button", class: "cell" + (f.id === frame.id ? " current" : ""), "data-frame": f.id,
        title: "step " + f.index + (f.mine ? " · your vote: " + labelName(f.mine) : " · not voted by you"),
        "aria-label": "step " + f.index,
        style: f.mine ? { background: labelColor(i === undefined ? -1 : i) } : null,
        onclick: () => { if (f.id !== frame.id) revisit(f.id); },
      }));
    });
    $("tl-title").textContent = ep.name + ": your labels";
    $("tl-legend").textContent = voted + " of " + ep.frames.length + " sampled frames voted by you";
  }

  function flash(letter) {
    const f = $("flash");
    f.replaceChildren(document.createTextNode(letter === "unsure" ? "?" : letter));
    const i = letter === "unsure" ? -1 : state.letterIndex[letter];
    f.style.color = "#fff";
    f.style.textShadow = "0 0 18px " + (i === undefined ? "#000" : getComputedStyle(document.documentElement).getPropertyValue("--label-" + (i % 8)));
    f.classList.add("show");
    requestAnimationFrame(() => requestAnimationFrame(() => f.classList.remove("show")));
  }

  function setBusy(on) {
    state.busy = on;
    $("busy").classList.toggle("on", on);
    renderProgress();
  }

  function rememberMine(frame, letter) {
    const ep = state.episodes.get(frame.episode);
    if (ep) {
      const f = ep.frames.find((x) => x.id === frame.id);
      if (f) f.mine = letter;
    }
  }

  // ---- actions ----
  // The queue's answer (a frame, or null when nothing is left) comes from GET next, or with a vote or a skip
  // sent with ?next=1 (the vote and the next frame's lease in one round trip).
  async function loadNext() {
    state.revisiting = false;
    try {
      await showQueued(await api("GET", "/api/projects/" + P + "/next"));
    } catch (err) {
      if (err.status === 401) return;
      $("stage-error-text").textContent = err.message;
      showOnly("error");
    }
  }

  async function showQueued(raw) {
    state.revisiting = false;
    if (raw === null) {  // 204 from next, or `next: null` after a vote or a skip
      state.current = null;
      showOnly("done");
      try { applyProgress(await api("GET", "/api/projects/" + P + "/progress")); } catch (e) { /* keep the old numbers */ }
      renderProgress();
      const parts = [];
      if (state.doneToday !== null) parts.push("You cast " + fmt.int(state.doneToday) + " votes today.");
      // Frames still open to this annotator but leased to others come back when those leases expire.
      if (state.remaining) parts.push(fmt.int(state.remaining) + " frame" + (state.remaining === 1 ? " is" : "s are") +
        " being labelled by others right now; if they leave, " + (state.remaining === 1 ? "it comes" : "they come") + " back to the queue in a few minutes.");
      $("done-stats").textContent = parts.join(" ");
      return;
    }
    applyProgress(raw.progress);
    renderProgress();
    await renderFrame(normFrame(raw));
  }

  // Every action holds `busy` until the next frame is on screen: a key pressed meanwhile is dropped rather than
  // applied to a frame the annotator has not seen yet.
  async function vote(letter) {
    const frame = state.current;
    if (!frame || state.busy) return;
    setBusy(true);
    flash(letter);
    try {
      const res = await api("PUT", "/api/frames/" + encodeURIComponent(frame.id) + "/vote?next=1", { label: letter });
      const previous = frame.mine;
      state.history.push({ frame: frame, previous: previous, label: letter });
      if (state.history.length > 200) state.history.shift();
      if (!previous) {
        state.doneToday = (state.doneToday || 0) + 1;
        if (state.remaining) state.remaining -= 1;
      }
      state.voteTimes.push(Date.now());
      frame.mine = letter;
      rememberMine(frame, letter);
      if (frame.suggestionAfter) revealAfterVote(frame, letter);
      // The answer's progress (counted after this vote) replaces the local guess above.
      await showQueued(res ? res.next : null);
    } catch (err) {
      if (err.status === 401) return;
      if (err.status === 409) {
        toast("Not saved: " + err.message + " Moving on to another frame.", "warn");
        await loadNext();
      } else {
        toast("Vote not saved: " + err.message, "error");
      }
    } finally {
      setBusy(false);
    }
  }

  async function skip() {
    const frame = state.current;
    if (!frame || state.busy) return;
    setBusy(true);
    try {
      // A revisited frame was not handed out by the queue: leaving it is not a skip.
      if (!state.revisiting) {
        const res = await api("POST", "/api/frames/" + encodeURIComponent(frame.id) + "/skip?next=1");
        toast("Skipped: the frame goes to someone else.", "info", 1500);
        await showQueued(res ? res.next : null);
      } else {
        await loadNext();
      }
    } catch (err) {
      if (err.status !== 401) toast("Skip failed: " + err.message, "error");
    } finally {
      setBusy(false);
    }
  }

  async function undo() {
    if (state.busy || !state.history.length) return;
    const item = state.history[state.history.length - 1];
    setBusy(true);
    try {
      const path = "/api/frames/" + encodeURIComponent(item.frame.id) + "/vote";
      if (item.previous) await api("PUT", path, { label: item.previous });
      else await api("DELETE", path);
      state.history.pop();
      if (!item.previous) {
        state.doneToday = Math.max(0, (state.doneToday || 0) - 1);
        if (state.remaining !== null) state.remaining += 1;
      }
      state.voteTimes.pop();
      item.frame.mine = item.previous;
      rememberMine(item.frame, item.previous);
      toast(item.previous ? "Vote restored to " + item.previous + "." : "Vote undone: label the frame again.", "ok", 1500);
      state.revisiting = false;
      await renderFrame(item.frame);
    } catch (err) {
      if (err.status !== 401) toast("Undo failed: " + err.message, "error");
    } finally {
      setBusy(false);
    }
  }

  async function revisit(frameId) {
    if (state.busy) return;
    setBusy(true);
    try {
      const raw = await api("GET", "/api/frames/" + encodeURIComponent(frameId));
      state.revisiting = true;
      const frame = normFrame(raw);
      if (frame.mine === null) frame.mine = mineFor(frame.episode, frame.id, null);
      await renderFrame(frame);
    } catch (err) {
      if (err.status !== 401) toast("Cannot open that frame: " + err.message, "error");
    } finally {
      setBusy(false);
    }
  }

  // ---- keys ----
  function buildKeyMap() {
    state.keyMap = {};
    state.labels.forEach((l, i) => {
      state.keyMap[l.letter.toLowerCase()] = l.letter;
      if (i < 9) state.keyMap[String(i + 1)] = l.letter;
    });
    // "u" is unsure unless the project uses U as a label letter.
    const unsureKey = state.keyMap.u ? "?" : "u";
    state.keyMap[unsureKey] = "unsure";
    $("unsure-key").textContent = unsureKey.toUpperCase();
  }

  document.addEventListener("keydown", (ev) => {
    if (DASIP.isTyping(ev) || ev.ctrlKey || ev.metaKey || ev.altKey) return;
    if (app.dataset.state !== "frame") return;
    if (ev.key === " " || ev.key === "Spacebar") { ev.preventDefault(); if (!ev.repeat) skip(); return; }
    if (ev.key === "Backspace") { ev.preventDefault(); if (!ev.repeat) undo(); return; }
    if (ev.key === "Enter") { ev.preventDefault(); if (!ev.repeat) togglePlay(); return; }
    if (ev.repeat) return; // a held key must not cast a vote on every frame that follows
    const target = state.keyMap[ev.key.toLowerCase()];
    if (target) { ev.preventDefault(); vote(target); }
  });
  // ---- motion context: play the episode's steps around the frame (GET /api/episodes/{id}/clip) ----
  // The clip is fetched only when asked for (Enter or the button), its images decoded before it starts, then
  // shown over the frame at the recorded rate, in a loop, until Enter again, a vote, or another frame.
  const clip = { token: 0, timer: null, steps: [], at: 0, center: null };
  function stopClip() {
    clip.token += 1;
    if (clip.timer) clearInterval(clip.timer);
    clip.timer = null;
    $("clip-img").hidden = true;
    $("clip-bar").hidden = true;
    app.dataset.playing = "off";
    $("btn-play").setAttribute("aria-pressed", "false");
    $("play-text").textContent = "Play ±1 s";
  }
  function showStep() {
    const s = clip.steps[clip.at];
    const view = $("clip-img");
    view.src = s.image_url;
    view.dataset.step = String(s.index);
    const here = s.index === clip.center;
    $("clip-caption").textContent = "step " + s.index + (here ? " · this frame" : " · " + (s.offset_s > 0 ? "+" : "") + s.offset_s.toFixed(1) + " s");
    $("clip-bar").classList.toggle("at-frame", here);
    $("clip-progress").style.width = (clip.steps.length > 1 ? (100 * clip.at) / (clip.steps.length - 1) : 100) + "%";
  }
  async function startClip() {
    const frame = state.current;
    if (!frame) return;
    const token = ++clip.token;
    app.dataset.playing = "loading";
    $("btn-play").setAttribute("aria-pressed", "true");
    $("play-text").textContent = "Loading…";
    let data;
    try {
      data = await api("GET", "/api/episodes/" + encodeURIComponent(frame.episode) + "/clip?center=" + encodeURIComponent(frame.index));
      const loaded = data.steps.map((s) => { const im = new Image(); im.src = s.image_url; return im; });
      await Promise.all(loaded.map((im) => im.decode().catch(() => null)));
    } catch (err) {
      if (token === clip.token) { stopClip(); if (err.status !== 401) toast("Cannot play the episode: " + err.message, "error"); }
      return;
    }
    if (token !== clip.token || state.current !== frame || !data.steps.length) return;
    clip.steps = data.steps;
    clip.center = data.center;
    clip.at = 0;
    showStep();
    $("clip-img").hidden = false;
    $("clip-bar").hidden = false;
    app.dataset.playing = "on";
    $("play-text").textContent = "Stop";
    clip.timer = setInterval(() => { clip.at = (clip.at + 1) % clip.steps.length; showStep(); }, 1000 / (data.fps || 10));
  }
  function togglePlay() { if (app.dataset.playing === "on" || app.dataset.playing === "loading") stopClip(); else startClip(); }
  $("btn-play").addEventListener("click", togglePlay);

  // Guidelines and each label's example frames (from the project settings), over the page; Esc closes.
  function renderGuide(project) {
    $("guide-text").replaceChildren(project.guidelines ? DASIP.markdown(project.guidelines)
      : el("p", { class: "muted", text: "This project has no guidelines yet: the label descriptions are all there is." }));
    $("guide-labels").replaceChildren(...state.labels.map((l, i) => el("div", { class: "guide-label", "data-letter": l.letter },
      el("div", {}, el("span", { class: "chip", style: { "--chip": labelColor(i) }, text: l.letter }), " ", el("strong", { text: l.name || l.letter })),
      el("div", { class: "small guide-text" }, DASIP.markdown(l.description || "")),
      (l.examples || []).length ? el("div", { class: "examples" }, l.examples.map((fid) => el("div", { class: "ex" },
        el("img", { src: "/api/frames/" + encodeURIComponent(fid) + "/image", alt: "example of " + l.letter, loading: "lazy" })))) : null)));
  }
  function toggleGuide(open) {
    const panel = $("guide");
    panel.hidden = open === undefined ? !panel.hidden : !open;
    $("btn-guide").setAttribute("aria-expanded", String(!panel.hidden));
  }
  $("btn-guide").addEventListener("click", () => toggleGuide());
  $("guide-close").addEventListener("click", () => toggleGuide(false));
  document.addEventListener("keydown", (ev) => { if (ev.key === "Escape" && !$("guide").hidden) toggleGuide(false); });

  $("btn-unsure").addEventListener("click", () => vote("unsure"));
  $("btn-skip").addEventListener("click", skip);
  $("btn-undo").addEventListener("click", undo);
  $("done-retry").addEventListener("click", () => { showOnly("loading"); loadNext(); });
  $("error-retry").addEventListener("click", () => { showOnly("loading"); start(); });
  // Buttons keep focus after a click; Space would then press the button again instead of skipping.
  document.addEventListener("mouseup", (ev) => { const b = ev.target.closest && ev.target.closest("button"); if (b) b.blur(); });

  async function start() {
    try {
      const project = await api("GET", "/api/projects/" + P);
      state.labels = (project.labels || project.label_set || []).map((l) => (typeof l === "string" ? { letter: l, name: l, description: "" } : l));
      state.letterIndex = {};
      state.labels.forEach((l, i) => { state.letterIndex[l.letter] = i; });
      buildKeyMap();
      renderLabels();
      renderGuide(project);
      // Your agreement with the consensus (once at the start: it changes slowly).
      api("GET", "/api/projects/" + P + "/my-quality").then((q) => {
        $("my-agree").textContent = q.agreement_with_consensus === null ? "–" : fmt.pct(q.agreement_with_consensus, 0);
      }).catch(() => { /* the number is optional */ });
      applyProgress(project.progress);
      renderProgress();
      await loadNext();
    } catch (err) {
      if (err.status === 401) return;
      $("stage-error-text").textContent = err.message;
      showOnly("error");
    }
  }
  start();
})();
