/* Quality control (researchers): spot-check agreed frames (accept / reject with a comment the annotators see),
 * gold frames (pick a frame, give its answer) with each annotator's accuracy, adjudications to undo. */
(function () {
  "use strict";
  const { api, el, fmt, labelColor, toast } = DASIP;
  const page = DASIP.pageData();
  const P = encodeURIComponent(page.project);
  const $ = (id) => document.getElementById(id);
  const app = $("quality-app");
  const state = { labels: [], letterIndex: {}, sample: [], current: null, busy: false };

  function chip(letter) {
    const i = letter === "unsure" ? -1 : state.letterIndex[letter];
    return el("span", { class: "chip", style: { "--chip": labelColor(i === undefined ? -1 : i) }, text: letter === "unsure" ? "?" : letter });
  }
  const pct = (x) => (x === null || x === undefined ? "–" : fmt.pct(x, 0));

  // ---- spot-check ----
  async function loadSample() {
    state.sample = await api("GET", "/api/projects/" + P + "/spot-check?n=20");
    await showNext();
  }

  async function showNext() {
    state.current = state.sample.shift() || null;
    $("spot-empty").hidden = !!state.current;
    $("spot-frame").hidden = !state.current;
    $("spot-left").textContent = state.current ? (state.sample.length + 1) + " in this sample" : "";
    if (!state.current) return;
    const f = await api("GET", "/api/frames/" + encodeURIComponent(state.current.id));
    const img = $("spot-img");
    img.src = f.image_url;
    img.dataset.frameId = String(state.current.id);
    $("spot-label").replaceChildren(chip(state.current.label));
    $("spot-method").textContent = state.current.method || "";
    $("spot-info").textContent = state.current.episode + " · step " + state.current.index + " · frame " + state.current.id;
    $("spot-votes").replaceChildren(...(f.votes || []).map((v) => el("div", { class: "vote" }, chip(v.label),
      el("span", { class: "who", text: v.user }), v.simulated ? el("span", { class: "badge sim", text: "simulated" }) : null)));
    $("spot-comment").value = "";
  }

  async function decide(decision) {
    if (!state.current || state.busy) return;
    state.busy = true;
    const id = state.current.id;
    try {
      await api("POST", "/api/frames/" + encodeURIComponent(id) + "/review", { decision: decision, comment: $("spot-comment").value });
      toast("Frame " + id + (decision === "accept" ? " accepted." : " rejected: it goes to the review queue."), "ok", 2000);
      await showNext();
      loadAnnotators();
    } catch (err) {
      if (err.status !== 401) toast("Not saved: " + err.message, "error");
    } finally {
      state.busy = false;
    }
  }

  // ---- annotators ----
  async function loadAnnotators() {
    const a = await api("GET", "/api/projects/" + P + "/agreement");
    $("q-annotators").querySelector("tbody").replaceChildren(...(a.annotators || []).map((u) => el("tr", { "data-user": u.user },
      el("td", {}, u.user, u.simulated ? el("span", { class: "badge sim", text: " simulated" }) : null),
      el("td", { class: "num", text: fmt.int(u.votes) }),
      el("td", { class: "num", text: pct(u.agreement_with_consensus) }),
      el("td", { class: "num gold-acc", text: pct(u.gold_accuracy) + (u.gold_votes ? " (" + u.gold_votes + ")" : "") }),
      el("td", { class: "num", text: fmt.int(u.accepted) }),
      el("td", { class: "num", text: fmt.int(u.rejected) }))));
  }

  // ---- gold ----
  async function loadGold() {
    const g = await api("GET", "/api/projects/" + P + "/gold");
    const body = $("gold-table").querySelector("tbody");
    body.replaceChildren(...g.frames.map((f) => el("tr", { "data-frame": f.frame_id },
      el("td", {}, el("img", { src: f.image_url, alt: "", style: { width: "40px", height: "40px", imageRendering: "pixelated" } }),
        " " + f.episode + " · " + f.index),
      el("td", {}, chip(f.label)), el("td", { class: "num", text: fmt.int(f.votes) }), el("td", { class: "num", text: fmt.int(f.correct) }),
      el("td", {}, el("button", { type: "button", class: "btn small ghost", text: "remove", onclick: async () => {
        try { await api("DELETE", "/api/frames/" + encodeURIComponent(f.frame_id) + "/gold"); loadGold(); } catch (err) { toast(err.message, "error"); }
      } })))));
    if (!g.frames.length) body.appendChild(el("tr", {}, el("td", { colspan: 5, class: "muted", text: "No gold frames yet: pick one above." })));
  }

  async function showGoldEpisode() {
    const strip = $("gold-frames");
    strip.replaceChildren();
    const id = $("gold-episode").value;
    if (!id) return;
    const ep = await api("GET", "/api/episodes/" + encodeURIComponent(id));
    (ep.frames || []).forEach((f) => strip.appendChild(el("button", {
      type: "button", class: "thumb", "data-frame": f.id, title: "step " + f.index,
      onclick: async () => {
        const label = $("gold-label").value;
        try {
          await api("PUT", "/api/frames/" + encodeURIComponent(f.id) + "/gold", { label: label });
          toast("Frame " + f.id + " is gold: " + label + ".", "ok", 1500);
          loadGold();
        } catch (err) { if (err.status !== 401) toast("Not saved: " + err.message, "error"); }
      },
    }, el("img", { src: f.image_url, alt: "" }), el("span", { class: "idx", text: String(f.index) }))));
  }

  // ---- adjudications ----
  async function loadAdjudications() {
    const list = await api("GET", "/api/projects/" + P + "/adjudications");
    const body = $("adj-table").querySelector("tbody");
    body.replaceChildren(...list.map((a) => el("tr", { "data-frame": a.frame_id },
      el("td", { text: a.episode + " · " + a.index + " (frame " + a.frame_id + ")" }), el("td", {}, chip(a.label)),
      el("td", { text: a.by || "–" }), el("td", { class: "small muted", text: fmt.date(a.at) }),
      el("td", {}, el("button", { type: "button", class: "btn small", text: "Undo", onclick: async () => {
        try {
          const c = await api("POST", "/api/frames/" + encodeURIComponent(a.frame_id) + "/adjudication/undo");
          toast("Frame " + a.frame_id + ": " + (c.method === "adjudicated" ? "back to " + c.label : "back to its votes (" + c.status + ")") + ".", "ok");
          loadAdjudications();
        } catch (err) { if (err.status !== 401) toast("Not undone: " + err.message, "error"); }
      } })))));
    if (!list.length) body.appendChild(el("tr", {}, el("td", { colspan: 5, class: "muted", text: "No adjudicated frames." })));
  }

  $("spot-accept").addEventListener("click", () => decide("accept"));
  $("spot-reject").addEventListener("click", () => decide("reject"));
  $("spot-next").addEventListener("click", () => showNext());
  $("gold-episode").addEventListener("change", showGoldEpisode);

  async function start() {
    try {
      const [p, episodes] = await Promise.all([api("GET", "/api/projects/" + P), api("GET", "/api/projects/" + P + "/episodes")]);
      state.labels = p.labels || [];
      state.labels.forEach((l, i) => { state.letterIndex[l.letter] = i; });
      $("gold-label").replaceChildren(...state.labels.map((l) => el("option", { value: l.letter, text: l.letter + " · " + (l.name || l.letter) })));
      $("gold-episode").replaceChildren(...episodes.map((e) => el("option", { value: e.id, text: e.name })));
      await Promise.all([loadSample(), loadAnnotators(), loadGold(), loadAdjudications(), showGoldEpisode()]);
      app.dataset.state = "ready";
    } catch (err) {
      if (err.status !== 401) toast("Cannot load quality control: " + err.message, "error");
    }
  }
  start();
})();
