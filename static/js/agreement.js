/* The agreement page: kappa and alpha, the annotator-vs-annotator confusion heat map, per-label and
 * per-annotator agreement, frames in review, and the phase-grammar flags. */
(function () {
  "use strict";
  const { api, el, fmt, labelColor } = DASIP;
  const page = DASIP.pageData();
  const P = encodeURIComponent(page.project);
  const $ = (id) => document.getElementById(id);

  function num(x) { return x === null || x === undefined ? null : Number(x); }
  function metric(obj, ...names) {
    for (const n of names) if (obj && obj[n] !== undefined && obj[n] !== null) return typeof obj[n] === "object" && obj[n].overall !== undefined ? obj[n].overall : obj[n];
    return null;
  }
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
    const raw = a.per_label || a.labels_agreement || {};
    if (Array.isArray(raw)) return raw.map((r) => ({ label: r.label || r.letter, kappa: num(r.kappa), alpha: num(r.alpha), frames: r.frames !== undefined ? r.frames : r.n }));
    return Object.entries(raw).map(([label, r]) => ({ label: label, kappa: num(r.kappa), alpha: num(r.alpha), frames: r.frames !== undefined ? r.frames : r.n }));
  }

  function render(a, project) {
    const letters = (project.labels || []).map((l) => l.letter);
    const letterIndex = {};
    letters.forEach((l, i) => { letterIndex[l] = i; });
    const kappa = num(metric(a, "fleiss_kappa", "kappa"));
    const alpha = num(metric(a, "krippendorff_alpha", "alpha"));
    $("m-kappa").textContent = fmt.fixed(kappa, 3);
    $("m-kappa-note").textContent = verdict(kappa);
    $("m-alpha").textContent = fmt.fixed(alpha, 3);
    $("m-alpha-note").textContent = verdict(alpha);
    const pr = a.progress || project.progress || {};
    const total = pr.frames !== undefined ? pr.frames : project.n_frames;
    const complete = pr.complete !== undefined ? pr.complete : pr.done;
    $("m-complete").textContent = fmt.int(complete) + " / " + fmt.int(total);
    $("m-complete-bar").style.width = (total ? (100 * complete) / total : 0).toFixed(1) + "%";
    $("m-complete-note").textContent = fmt.int(pr.votes) + " votes cast";
    const review = a.review !== undefined ? (typeof a.review === "object" ? a.review.frames : a.review) : (pr.review !== undefined ? pr.review : null);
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
        el("td", { class: "num", text: fmt.int(r.frames) }),
        el("td", {}, el("div", { class: "bar" }, el("i", { style: { width: (100 * k).toFixed(0) + "%", background: labelColor(letterIndex[r.label]) } })))));
    });

    const ab = $("annotators").querySelector("tbody");
    ab.replaceChildren();
    const people = a.annotators || a.per_annotator || [];
    if (!people.length) ab.appendChild(el("tr", {}, el("td", { colspan: 6, class: "empty", text: "No votes yet." })));
    people.forEach((p) => {
      const agree = num(p.agreement !== undefined ? p.agreement : p.agreement_with_consensus);
      ab.appendChild(el("tr", { "data-user": p.name },
        el("td", {}, el("strong", { text: p.name }), " ", p.simulated || p.is_simulated ? el("span", { class: "badge sim", title: "Votes cast by dasip simulate-annotators from the oracle phases", text: "simulated" }) : null),
        el("td", { class: "num", text: fmt.int(p.votes !== undefined ? p.votes : p.n_votes) }),
        el("td", { class: "num", text: fmt.int(p.unsure !== undefined ? p.unsure : p.n_unsure) }),
        el("td", { class: "num", text: fmt.pct(agree, 1) }),
        el("td", {}, el("div", { class: "bar ok" }, el("i", { style: { width: agree === null ? "0" : (100 * agree).toFixed(0) + "%" } }))),
        el("td", { class: "num", text: fmt.fixed(p.votes_per_hour, 0) })));
    });

    const gb = $("grammar").querySelector("tbody");
    gb.replaceChildren();
    const g = a.grammar || a.phase_grammar || {};
    const flags = Array.isArray(g) ? g : g.flags || g.episodes || [];
    if (g.order) $("grammar-order").textContent = g.order;
    if (!flags.length) gb.appendChild(el("tr", {}, el("td", { colspan: 4, class: "muted", text: "No episode breaks the order (among episodes with consensus labels)." })));
    flags.forEach((f) => {
      const id = f.episode_id !== undefined ? f.episode_id : f.id;
      gb.appendChild(el("tr", { "data-episode": id },
        el("td", { text: f.episode || f.name || ("episode " + id) }),
        el("td", { class: "mono", text: f.sequence || "" }),
        el("td", { text: f.problem || f.message || "" }),
        el("td", { class: "right" }, el("a", { href: "/projects/" + P + "/timeline?episode=" + encodeURIComponent(id), text: "open timeline" }))));
    });
  }

  async function load() {
    try {
      const [project, a] = await Promise.all([api("GET", "/api/projects/" + P), api("GET", "/api/projects/" + P + "/agreement")]);
      render(a, project);
      document.getElementById("agreement-app").dataset.state = "ready";
      $("a-error").hidden = true;
    } catch (err) {
      if (err.status === 401) return;
      $("a-error").textContent = "Cannot load the agreement: " + err.message;
      $("a-error").hidden = false;
    }
  }
  $("refresh").addEventListener("click", load);
  load();
})();
