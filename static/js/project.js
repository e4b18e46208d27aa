/* A project's overview: progress, my progress, the label set, episodes, exports and snapshots. */
(function () {
  "use strict";
  const { api, el, fmt, labelColor, toast } = DASIP;
  const page = DASIP.pageData();
  const me = page.me || {};
  const P = encodeURIComponent(page.project);
  const $ = (id) => document.getElementById(id);

  function fill(p) {
    $("p-title").textContent = p.title || p.name;
    $("p-sub").textContent = [p.title && p.title !== p.name ? p.name : null, p.description || null,
      fmt.int((p.counts || {}).episodes) + " episodes", "each frame needs " + p.k + " votes from distinct annotators"].filter(Boolean).join(" · ");
    const pr = p.counts || {};
    const total = pr.frames;
    const complete = (pr.resolved || 0) + (pr.review || 0);
    $("s-complete").textContent = fmt.int(complete) + " / " + fmt.int(total);
    $("s-complete-bar").style.width = (total ? (100 * complete) / total : 0).toFixed(1) + "%";
    $("s-complete-hint").textContent = total ? fmt.pct(complete / total, 1) + " of the project's frames" +
      (pr.stuck ? " · " + fmt.int(pr.stuck) + " stuck" : "") : "";
    // Stuck: open frames the project's annotators can no longer give their k votes (someone skipped them).
    $("p-stuck").hidden = !pr.stuck;
    if (pr.stuck) {
      $("p-stuck-count").textContent = fmt.int(pr.stuck) + (pr.stuck === 1 ? " frame is" : " frames are") + " stuck:";
      $("p-stuck-text").textContent = "the annotators who may label here cannot give " + (pr.stuck === 1 ? "it" : "them") +
        " the " + p.k + " votes each frame needs (someone skipped " + (pr.stuck === 1 ? "it" : "them") + "). " +
        (me.is_researcher ? "Reassign, lower the frame's k with a reason, or adjudicate." : "A researcher resolves them.");
    }
    const mine = p.progress || {};
    $("s-today").textContent = fmt.int(mine.done_today);
    $("s-remaining").textContent = fmt.int(mine.remaining) + " frames remaining for you";
    $("s-votes").textContent = fmt.int(pr.votes);
    const review = pr.review;
    $("s-review").textContent = fmt.int(review) + " frames in review" + (pr.stuck ? " · " + fmt.int(pr.stuck) + " stuck" : "");
    const link = $("review-link");
    if (link && (review || pr.stuck)) link.textContent = "Review queue (" + ((review || 0) + (pr.stuck || 0)) + ")";
    // Everyone's votes per minute by mode (people only, active time): GET /api/projects/{p} gives it to annotators too.
    if (p.votes_per_minute) showRates(p.votes_per_minute.frame, p.votes_per_minute.timeline);

    const body = $("label-table").querySelector("tbody");
    body.replaceChildren();
    (p.labels || []).forEach((l, i) => body.appendChild(el("tr", { "data-letter": l.letter },
      el("td", { style: { width: "36px" } }, el("span", { class: "chip", style: { "--chip": labelColor(i) }, text: l.letter })),
      el("td", {}, el("strong", { text: l.name || l.letter }),
        el("div", { class: "small muted guide-text" }, DASIP.markdown(l.description || "")),
        (l.examples || []).length ? el("div", { class: "examples" }, l.examples.map((fid) => el("div", { class: "ex" },
          el("img", { src: "/api/frames/" + encodeURIComponent(fid) + "/image", alt: "example of " + l.letter })))) : null))));
    // The consensus rule, named as what it is.
    $("rule-text").textContent = p.consensus ? "Consensus: " + p.consensus.text + "." : "";
    $("guide-card").hidden = !p.guidelines;
    $("guide-text").replaceChildren(DASIP.markdown(p.guidelines || ""));
  }

  function showRates(frame, timeline) {
    $("s-rate").textContent = fmt.fixed(frame, 0) + " · " + fmt.fixed(timeline, 0);
    if (frame && timeline) $("s-rate-hint").textContent = "frame mode · timeline mode (" + fmt.fixed(timeline / frame, 1) + "×)";
  }

  async function loadEpisodes() {
    const body = $("ep-table").querySelector("tbody");
    try {
      const raw = await api("GET", "/api/projects/" + P + "/episodes");
      const list = raw;
      body.replaceChildren();
      if (!list.length) body.appendChild(el("tr", {}, el("td", { colspan: 5, class: "empty", text: "No episodes yet." })));
      list.slice(0, 200).forEach((e) => body.appendChild(el("tr", {},
        el("td", { text: e.name || "episode " + e.id }),
        el("td", { class: "num", text: fmt.int(e.frames) }),
        el("td", {}, el("div", { class: "bar ok", title: fmt.int(e.votes) + " of " + fmt.int(e.votes_needed) + " votes" },
          el("i", { style: { width: (e.votes_needed ? (100 * e.votes) / e.votes_needed : 0).toFixed(0) + "%" } }))),
        el("td", { class: "num", text: fmt.int(e.my_votes) }),
        el("td", { class: "right" }, el("a", { href: "/projects/" + P + "/timeline?episode=" + encodeURIComponent(e.id), text: "timeline" })))));
      if (list.length > 200) body.appendChild(el("tr", {}, el("td", { colspan: 5, class: "muted small", text: (list.length - 200) + " more episodes" })));
    } catch (err) {
      if (err.status !== 401) body.replaceChildren(el("tr", {}, el("td", { colspan: 5, class: "muted", text: "Episodes unavailable: " + err.message })));
    }
  }

  // The caller's own quality: agreement with the consensus, accuracy on gold frames (which ones is never said),
  // and reviewers' decisions with their comments on frames they voted.
  async function loadMine() {
    try {
      const q = await api("GET", "/api/projects/" + P + "/my-quality");
      $("m-agree").textContent = q.agreement_with_consensus === null ? "–" : fmt.pct(q.agreement_with_consensus, 0);
      $("m-agree-hint").textContent = "over " + fmt.int(q.resolved_voted) + " resolved frames you voted";
      $("m-gold").textContent = q.gold.accuracy === null ? "–" : fmt.pct(q.gold.accuracy, 0);
      $("m-gold-hint").textContent = q.gold.votes ? q.gold.correct + " of " + q.gold.votes + " right" : "none voted yet";
      $("m-reviews").textContent = fmt.int(q.reviews.accepted) + " · " + fmt.int(q.reviews.rejected);
      $("m-feedback").replaceChildren(...q.feedback.slice(0, 10).map((f) => el("div", { class: "row feedback", "data-frame": f.frame_id },
        el("img", { src: f.image_url, alt: "", style: { width: "48px", height: "48px", imageRendering: "pixelated", borderRadius: "4px" } }),
        el("div", { style: { flex: "1" } },
          el("span", { class: "badge " + (f.decision === "rejected" ? "bad" : "ok"), text: f.decision }),
          " your vote " + f.my_label + (f.consensus ? " · consensus " + f.consensus : "") + (f.reviewer ? " · " + f.reviewer : ""),
          f.comment ? el("div", { class: "small comment", text: "“" + f.comment + "”" }) : null))));
    } catch (err) {
      if (err.status !== 401) $("m-feedback").replaceChildren(el("span", { class: "muted", text: "Unavailable: " + err.message }));
    }
  }

  async function loadSnapshots() {
    const table = $("snap-table");
    if (!table) return;
    const body = table.querySelector("tbody");
    try {
      const raw = await api("GET", "/api/projects/" + P + "/snapshots");
      const list = raw;
      body.replaceChildren();
      if (!list.length) body.appendChild(el("tr", {}, el("td", { colspan: 4, class: "muted", text: "No snapshots yet: training freezes one, or freeze it here." })));
      list.slice(0, 10).forEach((s) => body.appendChild(el("tr", {},
        el("td", { class: "mono", text: s.id }), el("td", { text: fmt.date(s.created_at) }),
        el("td", { class: "num", text: fmt.int(s.n_frames) }), el("td", { class: "mono", text: String(s.content_hash || "").slice(0, 12) }))));
    } catch (err) {
      if (err.status !== 401) body.replaceChildren(el("tr", {}, el("td", { colspan: 4, class: "muted", text: "Snapshots unavailable: " + err.message })));
    }
  }

  // What an export leaves out and why (X-DASIP-Left-Out: N, X-DASIP-Left-Out-Why: waiting=a; stuck=b; review=c).
  function leftOut(headers) {
    const total = Number(headers.get("x-dasip-left-out") || 0);
    if (!total) return "No frame left out.";
    const why = {};
    (headers.get("x-dasip-left-out-why") || "").split(";").forEach((part) => {
      const [key, value] = part.split("=");
      if (key && value) why[key.trim()] = Number(value);
    });
    const words = [["waiting", "waiting for votes"], ["stuck", "stuck"], ["review", "in review"]]
      .filter(([key]) => why[key]).map(([key, text]) => fmt.int(why[key]) + " " + text);
    return fmt.int(total) + " frame" + (total === 1 ? "" : "s") + " left out (no consensus yet): " + words.join(", ") + ".";
  }

  // Downloads go through fetch, so a failed export shows its message instead of a JSON file download.
  async function download(format, button) {
    button.disabled = true;
    const label = button.textContent;
    button.textContent = "Preparing…";
    try {
      const resp = await fetch("/api/projects/" + P + "/export?format=" + encodeURIComponent(format), { credentials: "same-origin" });
      if (!resp.ok) {
        let body = null;
        try { body = await resp.json(); } catch (e) { body = null; }
        if (resp.status === 401) { window.location.assign(DASIP.loginUrl(true)); return; }
        throw new DASIP.ApiError(resp.status, DASIP.messageFrom(resp.status, body), body);
      }
      const blob = await resp.blob();
      const disposition = resp.headers.get("content-disposition") || "";
      const match = /filename\*?=(?:UTF-8'')?"?([^";]+)"?/i.exec(disposition);
      const name = match ? decodeURIComponent(match[1]) : page.project + "." + format;
      const url = URL.createObjectURL(blob);
      const a = el("a", { href: url, download: name });
      document.body.appendChild(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(url), 10000);
      const snap = resp.headers.get("x-dasip-snapshot");
      toast("Exported " + name + (snap ? " (snapshot " + snap + ")" : "") + ". " + leftOut(resp.headers), "ok", 8000);
      loadSnapshots();
    } catch (err) {
      toast("Export failed: " + err.message, "error");
    } finally {
      button.disabled = false;
      button.textContent = label;
    }
  }
  document.querySelectorAll("[data-export]").forEach((b) => b.addEventListener("click", () => download(b.dataset.export, b)));

  const snapButton = $("snap-create");
  if (snapButton) {
    snapButton.addEventListener("click", async () => {
      snapButton.disabled = true;
      try {
        const s = await api("POST", "/api/projects/" + P + "/snapshots");
        toast("Snapshot " + s.id + " frozen: " + fmt.int(s.n_frames) + " frames.", "ok");
        loadSnapshots();
      } catch (err) {
        if (err.status !== 401) toast("No snapshot: " + err.message, "error");
      } finally {
        snapButton.disabled = false;
      }
    });
  }

  async function start() {
    try {
      fill(await api("GET", "/api/projects/" + P));
      document.getElementById("project-app").dataset.state = "ready";
    } catch (err) {
      if (err.status === 401) return;
      $("p-error").textContent = err.status === 404 ? "There is no project named " + page.project + "." : "Cannot load the project: " + err.message;
      $("p-error").hidden = false;
      return;
    }
    loadEpisodes();
    loadMine();
    if (me.is_researcher) loadSnapshots();
  }
  start();
})();
