/* The review page: a researcher decides the consensus of tied / unsure frames, one after another. */
(function () {
  "use strict";
  const { api, el, toast, fmt, labelColor } = DASIP;
  const page = DASIP.pageData();
  const P = encodeURIComponent(page.project);
  const $ = (id) => document.getElementById(id);
  const app = $("review-app");

  const state = { labels: [], letterIndex: {}, keyMap: {}, queue: [], at: 0, current: null, busy: false, done: 0 };

  function chip(letter) {
    const i = letter === "unsure" ? -1 : state.letterIndex[letter];
    return el("span", { class: "chip", style: { "--chip": labelColor(i === undefined ? -1 : i) }, text: letter === "unsure" ? "?" : letter });
  }
  function show(which) {
    $("stage-loading").hidden = which !== "loading";
    $("stage-done").hidden = which !== "done";
    $("frame-img").hidden = which !== "frame";
    $("frame-info").hidden = which !== "frame";
    app.dataset.state = which;
  }

  function renderLabels() {
    const box = $("labels");
    box.replaceChildren();
    state.labels.forEach((l, i) => box.appendChild(el("button", {
      type: "button", class: "label-btn compact", "data-label": l.letter, style: { "--chip": labelColor(i) }, title: l.description || "",
      onclick: () => decide(l.letter),
    }, el("span", { class: "key", text: l.letter }), el("span", { class: "name", text: "Decide: " + (l.name || l.letter) }),
    el("span", { class: "desc", text: l.description || "" }))));
  }

  // `item`: a ReviewItem of GET /api/projects/{p}/review; `f`: the FrameDetail (app/schemas/review.py, frames.py).
  async function showFrame(item) {
    const id = item.id;
    let f;
    try {
      f = await api("GET", "/api/frames/" + encodeURIComponent(id));
    } catch (err) {
      if (err.status !== 401) toast("Cannot open frame " + id + ": " + err.message, "error");
      return;
    }
    state.current = { id: id, raw: f };
    const img = $("frame-img");
    img.src = f.image_url;
    img.classList.add("pixelated");
    img.dataset.frameId = String(id);
    $("frame-info").textContent = f.episode.name + " · step " + f.index + " · frame " + id;
    show("frame");
    const reasons = { tie: "tied votes", unsure: "too many “unsure”", stuck: "stuck" };
    const reason = item.reason;
    $("r-reason").textContent = reasons[reason] || reason;
    showStuck(reason === "stuck" ? item : null);
    const counts = f.consensus.counts;
    const total = Object.values(counts).reduce((s, v) => s + Number(v || 0), 0);
    const dist = $("r-dist");
    dist.replaceChildren();
    Object.entries(counts).sort((a, b) => b[1] - a[1]).forEach(([label, n]) => dist.appendChild(el("div", { class: "drow" },
      chip(label), el("div", { class: "bar" }, el("i", { style: { width: (total ? (100 * n) / total : 0) + "%", background: label === "unsure" ? "var(--label-unsure)" : labelColor(state.letterIndex[label]) } })),
      el("span", { class: "num", text: String(n) }))));
    const votes = $("r-votes");
    votes.replaceChildren();
    f.votes.forEach((v) => votes.appendChild(el("div", { class: "vote" },
      chip(v.label), el("span", { class: "who", text: v.user }),
      v.simulated ? el("span", { class: "badge sim", text: "simulated" }) : null,
      v.mode === "timeline" ? el("span", { class: "badge", text: "timeline" }) : null)));
    if (!f.votes.length) votes.appendChild(el("div", { class: "small muted", text: "no votes yet" }));
    $("btn-timeline").href = "/projects/" + P + "/timeline?episode=" + encodeURIComponent(f.episode.id);
    const strip = $("filmstrip");
    strip.replaceChildren();
    f.neighbours.forEach((n) => strip.appendChild(el("div", { class: "thumb" + (n.current ? " current" : "") },
      el("img", { src: n.image_url, alt: "" }), el("span", { class: "idx", text: String(n.index) }))));
  }

  // A stuck frame: who skipped it (give it back to them), or lower its own k with a reason.
  function showStuck(item) {
    $("r-stuck").hidden = !item;
    if (!item) return;
    $("r-stuck-why").textContent = "It has " + item.n_votes + " of its " + item.k + " votes and " + item.why + ".";
    const box = $("r-reassign");
    box.replaceChildren();
    item.skipped_by.forEach((name) => box.appendChild(el("button", {
      type: "button", class: "btn small", "data-reassign": name, text: "Give back to " + name,
      onclick: () => act(() => api("POST", "/api/frames/" + encodeURIComponent(item.id) + "/reassign", { user: name }),
        "Frame " + item.id + " goes back to " + name + "'s queue."),
    })));
    const k = $("r-lower-k");
    k.max = String(item.k - 1);
    k.value = String(Math.max(1, item.n_votes));
    $("r-lower-reason").value = "";
  }

  // The counters above the frame: frames settled on this page, and frames left in review.
  function addDone(delta) {
    state.done = Math.max(0, state.done + delta);
    $("r-done").textContent = String(state.done);
  }
  function addLeft(delta) {
    $("r-left").textContent = fmt.int(Math.max(0, Number($("r-left").textContent.replace(/,/g, "")) + delta));
  }

  // The current frame is settled (decided, given back, its k lowered): count it, drop it from the queue, go on.
  async function frameDone(message, ms) {
    addDone(1);
    addLeft(-1);
    toast(message, "ok", ms);
    state.queue.splice(state.at, 1);
    state.at -= 1;
    await advance();
  }

  // One remedy for the current frame; on success it leaves the queue.
  async function act(request, message) {
    if (!state.current || state.busy) return;
    state.busy = true;
    try {
      await request();
      await frameDone(message, 2000);
    } catch (err) {
      if (err.status !== 401) toast("Not saved: " + err.message, "error");
    } finally {
      state.busy = false;
    }
  }

  $("r-lower").addEventListener("submit", (ev) => {
    ev.preventDefault();
    if (!state.current) return;
    const id = state.current.id;
    const k = Number($("r-lower-k").value);
    const reason = $("r-lower-reason").value;
    act(() => api("PUT", "/api/frames/" + encodeURIComponent(id) + "/k", { k: k, reason: reason }),
      "Frame " + id + " now needs " + k + " vote" + (k === 1 ? "" : "s") + ".");
  });

  async function loadQueue() {
    try {
      const raw = await api("GET", "/api/projects/" + P + "/review");
      state.queue = raw.frames;
      state.at = 0;
      $("r-left").textContent = fmt.int(raw.total);
      if (!state.queue.length) { show("done"); return; }
      await showFrame(state.queue[0]);
    } catch (err) {
      if (err.status !== 401) { toast("Cannot load the review queue: " + err.message, "error"); show("done"); }
    }
  }

  async function advance() {
    state.at += 1;
    if (state.at >= state.queue.length) { await loadQueue(); return; }
    await showFrame(state.queue[state.at]);
  }

  async function decide(letter) {
    if (!state.current || state.busy) return;
    state.busy = true;
    try {
      await api("PUT", "/api/frames/" + encodeURIComponent(state.current.id) + "/adjudication", { label: letter });
      state.last = { id: state.current.id, item: state.queue[state.at], letter: letter };
      showLast();
      await frameDone("Frame " + state.current.id + " decided: " + letter + ".", 1500);
    } catch (err) {
      if (err.status !== 401) toast("Not saved: " + err.message, "error");
    } finally {
      state.busy = false;
    }
  }

  // The last decision of this page can be taken back: the frame gets what the decision replaced, and comes back.
  function showLast() {
    $("r-last").hidden = !state.last;
    if (state.last) $("r-last-text").textContent = "Frame " + state.last.id + " decided: " + state.last.letter;
  }
  async function undoLast() {
    const last = state.last;
    if (!last || state.busy) return;
    state.busy = true;
    try {
      const c = await api("POST", "/api/frames/" + encodeURIComponent(last.id) + "/adjudication/undo");
      state.last = null;
      showLast();
      addDone(-1);
      toast("Decision on frame " + last.id + " undone (" + (c.label ? c.label : c.status) + ").", "ok", 1500);
      if (c.status !== "resolved" && last.item) {  // back in review: show it again, the current frame comes next
        const pos = Math.max(0, Math.min(state.at, state.queue.length));
        state.queue.splice(pos, 0, last.item);
        state.at = pos;
        addLeft(1);
        await showFrame(last.item);
      }
    } catch (err) {
      if (err.status !== 401) toast("Not undone: " + err.message, "error");
    } finally {
      state.busy = false;
    }
  }
  $("r-undo").addEventListener("click", undoLast);

  document.addEventListener("keydown", (ev) => {
    if (!DASIP.isTyping(ev) && ev.key === "Backspace" && !ev.repeat && state.last) { ev.preventDefault(); undoLast(); return; }
    if (DASIP.isTyping(ev) || ev.ctrlKey || ev.metaKey || ev.altKey || ev.repeat || app.dataset.state !== "frame") return;
    if (ev.key === " ") { ev.preventDefault(); advance(); return; }
    const letter = state.keyMap[ev.key.toLowerCase()];
    if (letter) { ev.preventDefault(); decide(letter); }
  });
  $("btn-next").addEventListener("click", advance);
  document.addEventListener("mouseup", (ev) => { const b = ev.target.closest && ev.target.closest("button"); if (b) b.blur(); });

  async function start() {
    try {
      const p = await api("GET", "/api/projects/" + P);
      state.labels = p.labels || [];
      state.labels.forEach((l, i) => { state.letterIndex[l.letter] = i; state.keyMap[l.letter.toLowerCase()] = l.letter; });
      renderLabels();
      await loadQueue();
    } catch (err) {
      if (err.status !== 401) toast("Cannot load the project: " + err.message, "error");
    }
  }
  start();
})();
