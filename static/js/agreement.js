/* The agreement page: kappa and alpha, the annotator-vs-annotator confusion heat map, per-label and
 * per-annotator agreement, frames in review, and the phase-grammar flags. */
(function () {
  "use strict";
  const { api, el, fmt, labelColor } = DASIP;
  const page = DASIP.pageData();
  const P = encodeURIComponent(page.project);
  const $ = (id) => document.getElementById(id);

  function num(x) { return x === null || x === undefined ? null : Number(x); }
  // Landis & Koch's words, so a number means something to a newcomer.
  function verdict(k) {
    if (k === null || Number.isNaN(k)) return "not enough votes yet";
    if (k < 0) return "worse than chance";
    if (k < 0.2) return "slight agreement";
    if (k < 0.4) return "fair agreement";
    if (k < 0.6) return "moderate agreement";
    if (k < 0.8) return "substantial agreement";
    return "almost perfect agreement";
  }

  function renderConfusion(conf, letters, letterIndex) {
    const table = $("confusion");
    table.replaceChildren();
    if (!conf) { table.appendChild(el("tr", {}, el("td", { class: "muted", text: "No pairs of votes yet." }))); return; }
    const labels = conf.labels || letters;
    const m = conf.matrix || conf.counts || [];
    const head = el("tr", {}, el("th", { text: "" }), labels.map((l) => el("th", { scope: "col" }, chipFor(l, letterIndex))));
    table.appendChild(el("thead", {}, head));
    const body = el("tbody");
    let worst = null;
    labels.forEach((a, i) => {
      const row = m[i] || [];
      const total = row.reduce((s, v) => s + Number(v || 0), 0);
      const tr = el("tr", {}, el("th", { scope: "row" }, chipFor(a, letterIndex)));
      labels.forEach((b, j) => {
        const v = Number(row[j] || 0);
        const share = total ? v / total : 0;
        if (i < j && v > 0 && a !== "unsure" && b !== "unsure") {
          const sym = v + Number((m[j] || [])[i] || 0);
          if (!worst || sym > worst.n) worst = { a: a, b: b, n: sym, i: i, j: j };
        }
        const hue = i === j ? "31, 122, 63" : "180, 35, 24";
        tr.appendChild(el("td", {
          class: (i === j ? "diag" : "") + (share > 0.45 ? " hot" : ""), "data-a": a, "data-b": b,
          title: a + " vs " + b + ": " + v + " pairs (" + fmt.pct(share, 1) + " of row " + a + ")",
          style: { background: v ? "rgba(" + hue + ", " + (0.08 + 0.85 * share).toFixed(3) + ")" : "#f8f9fa" },
          text: v ? fmt.int(v) : "·",
        }));
      });
      body.appendChild(tr);
    });
    table.appendChild(body);
    table.appendChild(el("caption", { text: "counts of vote pairs; green diagonal = agreement, red = confusion" }));
    const note = $("confusion-note");
    const top = (conf.top_pairs || []).find((t) => !t.labels.includes("unsure"));
    if (top) worst = { a: top.labels[0], b: top.labels[1], n: top.count };
    if (worst) {
      table.querySelectorAll('td[data-a="' + worst.a + '"][data-b="' + worst.b + '"], td[data-a="' + worst.b + '"][data-b="' + worst.a + '"]')
        .forEach((td) => td.classList.add("boundary"));
      note.replaceChildren("Most confused pair: ", chipFor(worst.a, letterIndex), " vs ", chipFor(worst.b, letterIndex),
        " (" + fmt.int(worst.n) + " pairs of votes). The paper found the Near vs Grabbing boundary the hardest.");
    } else {
      note.textContent = "";
    }
  }

  function chipFor(letter, letterIndex) {
    const i = letter === "unsure" ? -1 : letterIndex[letter];
    return el("span", { class: "chip", style: { "--chip": labelColor(i === undefined ? -1 : i) }, text: letter === "unsure" ? "?" : letter });
  }

  function perLabelRows(a) {
    return Object.entries(a.per_label).map(([label, r]) => ({
      label: label, kappa: num(r.fleiss_kappa), alpha: num(r.krippendorff_alpha), votes: r.votes,
    }));
  }

  function render(a, project) {
    const letters = project.labels.map((l) => l.letter);
    const letterIndex = {};
    letters.forEach((l, i) => { letterIndex[l] = i; });
    const kappa = num(a.fleiss_kappa);
    const alpha = num(a.krippendorff_alpha);
    $("m-kappa").textContent = fmt.fixed(kappa, 3);
    $("m-kappa-note").textContent = verdict(kappa) + " · over " + fmt.int(a.fleiss_frames) + " frames with all their votes";
    $("m-alpha").textContent = fmt.fixed(alpha, 3);
    $("m-alpha-note").textContent = verdict(alpha);
    const pr = a.progress;
    const total = pr.frames;
    const complete = pr.resolved + pr.review;
    $("m-complete").textContent = fmt.int(complete) + " / " + fmt.int(total);
    $("m-complete-bar").style.width = (total ? (100 * complete) / total : 0).toFixed(1) + "%";
    $("m-complete-note").textContent = fmt.int(pr.votes) + " votes cast";
    const review = a.review;
    $("m-review").textContent = fmt.int(review);
    if (review) $("review-btn").textContent = "Review queue (" + review + ")";

    renderConfusion(a.confusion, letters, letterIndex);

    const body = $("per-label").querySelector("tbody");
    body.replaceChildren();
    perLabelRows(a).forEach((r) => {
      const k = r.kappa === null ? 0 : Math.max(0, r.kappa);
      body.appendChild(el("tr", { "data-label": r.label },
        el("td", {}, chipFor(r.label, letterIndex), " ", (project.labels[letterIndex[r.label]] || {}).name || ""),
        el("td", { class: "num", text: fmt.fixed(r.kappa, 2) }), el("td", { class: "num", text: fmt.fixed(r.alpha, 2) }),
        el("td", { class: "num", text: fmt.int(r.votes) }),
        el("td", {}, el("div", { class: "bar" }, el("i", { style: { width: (100 * k).toFixed(0) + "%", background: labelColor(letterIndex[r.label]) } })))));
    });

    const ab = $("annotators").querySelector("tbody");
    ab.replaceChildren();
    const people = a.annotators;
    if (!people.length) ab.appendChild(el("tr", {}, el("td", { colspan: 7, class: "empty", text: "No votes yet." })));
    people.forEach((p) => {
      const agree = num(p.agreement_with_consensus);
      const oracle = num(p.agreement_with_oracle);
      ab.appendChild(el("tr", { "data-user": p.user },
        el("td", {}, el("strong", { text: p.user }), " ", p.simulated ? el("span", { class: "badge sim", title: "Votes cast by dasip simulate-annotators from the oracle phases", text: "simulated" }) : null),
        el("td", { class: "num", text: fmt.int(p.votes) }),
        el("td", { class: "num", text: fmt.int(p.unsure) }),
        el("td", { class: "num", title: agree === null ? "none of this annotator's frames is resolved yet" : "", text: agree === null ? "–" : fmt.pct(agree, 1) }),
        el("td", {}, el("div", { class: "bar ok" }, el("i", { style: { width: agree === null ? "0" : (100 * agree).toFixed(0) + "%" } }))),
        el("td", { class: "num", text: oracle === null ? "–" : fmt.pct(oracle, 1) }),
        el("td", { class: "num", text: fmt.fixed(p.votes_per_hour, 0) })));
    });
    renderModes(a.votes_per_minute_by_mode);
    renderSuggester(a.suggester);

    const gb = $("grammar").querySelector("tbody");
    gb.replaceChildren();
    const g = a.phase_grammar;
    const flags = g.flagged;
    $("grammar-summary").textContent = !g.checked ? "Not checked for this label set."
      : fmt.int(g.episodes_flagged) + " of " + fmt.int(g.episodes_checked) + " episodes with consensus labels break the order.";
    if (!flags.length) gb.appendChild(el("tr", {}, el("td", { colspan: 4, class: "muted", text: "No episode breaks the order." })));
    flags.forEach((f) => {
      const breaks = f.breaks.map((b) => b.label + " at step " + b.index + " after " + b.after + " (step " + b.after_index + ")");
      gb.appendChild(el("tr", { "data-episode": f.episode_id },
        el("td", { text: f.episode }),
        el("td", {}, el("span", { class: "row", style: { gap: "3px" } }, f.sequence.split(" ").filter(Boolean).map((l) => chipFor(l, letterIndex)))),
        el("td", { class: "small", text: breaks.slice(0, 3).join("; ") + (breaks.length > 3 ? "; +" + (breaks.length - 3) + " more" : "") }),
        el("td", { class: "right" }, el("a", { class: "btn small", href: "/projects/" + P + "/timeline?episode=" + encodeURIComponent(f.episode_id), text: "Open timeline" }))));
    });
  }

  // The machine suggestions against people and the consensus (a suggestion is never a vote: nothing above counts it).
  function renderSuggester(sg) {
    const card = $("suggester-card");
    card.hidden = !sg || !sg.frames_with_suggestion;
    if (card.hidden) return;
    const from = sg.source === "difficulty" ? "the policy's difficulty labels" : (sg.artifact_id || sg.source);
    $("sg-summary").textContent = fmt.int(sg.frames_with_suggestion) + " frames have a suggestion (" + from +
      "). It equals the consensus on " + fmt.pct(sg.vs_consensus, 1) + " of " + fmt.int(sg.vs_consensus_frames) + " resolved frames" +
      (sg.vs_oracle === null ? "" : " and the oracle phase on " + fmt.pct(sg.vs_oracle, 1)) + "." +
      (sg.display === "before" ? " Annotators see it before they vote, so their agreement with it is anchored." : "");
    $("sg-annotators").querySelector("tbody").replaceChildren(...(sg.annotators || []).map((p) => el("tr", { "data-user": p.user },
      el("td", { text: p.user }), el("td", { class: "num", text: fmt.int(p.votes) }), el("td", { class: "num", text: fmt.pct(p.agreement, 1) }))));
  }

  function renderModes(modes) {
    const box = $("modes");
    box.replaceChildren();
    const names = { frame: "frame by frame", timeline: "episode timeline" };
    const entries = Object.entries(modes);
    if (!entries.length) { box.appendChild(el("span", { class: "muted small", text: "No votes yet." })); return; }
    entries.forEach(([mode, m]) => box.appendChild(el("div", { class: "stat", "data-mode": mode },
      el("span", { class: "value", text: fmt.fixed(m.votes_per_minute, 0) }),
      el("span", { class: "label", text: "votes / min, " + (names[mode] || mode) }),
      el("span", { class: "hint", text: fmt.int(m.votes) + " votes in " + fmt.fixed(m.active_minutes, 1) + " active minutes" }))));
    if (modes.frame && modes.timeline && modes.frame.votes_per_minute) {
      box.appendChild(el("div", { class: "stat" }, el("span", { class: "value", text: fmt.fixed(modes.timeline.votes_per_minute / modes.frame.votes_per_minute, 1) + "×" }),
        el("span", { class: "label", text: "timeline mode vs frame by frame" })));
    }
  }

  async function load() {
    const refresh = $("refresh");
    refresh.disabled = true;
    refresh.textContent = "Computing…";
    try {
      const [project, a] = await Promise.all([api("GET", "/api/projects/" + P), api("GET", "/api/projects/" + P + "/agreement")]);
      render(a, project);
      document.getElementById("agreement-app").dataset.state = "ready";
      $("a-error").hidden = true;
    } catch (err) {
      if (err.status === 401) return;
      $("a-error").textContent = "Cannot load the agreement: " + err.message;
      $("a-error").hidden = false;
    } finally {
      refresh.disabled = false;
      refresh.textContent = "Refresh";
    }
  }
  $("refresh").addEventListener("click", load);
  load();
})();
