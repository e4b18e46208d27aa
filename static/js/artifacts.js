/* The artifact registry: /artifacts (grouped by snapshot, metrics side by side, best accuracy marked) and
 * /artifacts/{id} (metrics per label, studies, mapping, confusion plot, details). */
(function () {
  "use strict";
  const { api, el, fmt, labelColor } = DASIP;
  const page = DASIP.pageData();
  const $ = (id) => document.getElementById(id);
  const pct = (x) => (x === null || x === undefined ? "–" : fmt.pct(x, 1));
  const ms = (x) => (x === null || x === undefined ? "–" : fmt.fixed(x, 2) + " ms");

  function showError(id, text) { $(id).textContent = text; $(id).hidden = !text; }

  // ------------------------------------------------------------------------------------------ /artifacts
  function listPage() {
    async function setup() {
      const sel = $("a-project");
      sel.appendChild(el("option", { value: "", text: "all" }));
      try {
        const projects = await api("GET", "/api/projects");
        projects.forEach((p) => sel.appendChild(el("option", { value: p.name, text: p.name, selected: p.name === page.chosen })));
      } catch (err) { /* all only */ }
      sel.addEventListener("change", load);
      $("a-kind").addEventListener("change", load);
      load();
    }

    async function load() {
      const q = new URLSearchParams();
      if ($("a-project").value) q.set("project", $("a-project").value);
      if ($("a-kind").value) q.set("kind", $("a-kind").value);
      let list;
      try { list = await api("GET", "/api/artifacts?" + q.toString()); } catch (err) { showError("a-error", err.message); return; }
      showError("a-error", "");
      const groups = new Map();
      list.forEach((a) => {
        const key = a.snapshot_id || "(no snapshot)";
        if (!groups.has(key)) groups.set(key, []);
        groups.get(key).push(a);
      });
      const box = $("a-groups");
      box.replaceChildren();
      if (!list.length) box.appendChild(el("div", { class: "card empty", text: "No artifacts yet: start a training job on the Jobs page." }));
      for (const [snap, arts] of groups) {
        const best = Math.max(...arts.map((a) => (a.metrics && typeof a.metrics.accuracy === "number" ? a.metrics.accuracy : -1)));
        const first = arts[0];
        box.appendChild(el("div", { class: "card flush snap-card", dataset: { snapshot: snap } },
          el("div", { style: { padding: "14px 16px 4px" } },
            el("h2", { style: { margin: 0 } }, "Snapshot ", el("code", { text: snap })),
            el("div", { class: "small muted", text: [first.project ? "project " + first.project : null,
              first.snapshot_hash ? "sha256 " + first.snapshot_hash.slice(0, 12) + "…" : null, arts.length + " artifact" + (arts.length > 1 ? "s" : "")].filter(Boolean).join(" · ") })),
          el("table", { class: "table" },
            el("thead", {}, el("tr", {}, ["artifact", "kind · task", "accuracy", "macro F1", "majority", "latency (median)", "p95", "created", "job", ""].map((h, i) =>
              el("th", { class: i >= 2 && i <= 6 ? "num" : null, text: h })))),
            el("tbody", {}, arts.map((a) => {
              const m = a.metrics || {};
              return el("tr", { dataset: { artifact: a.id } },
                el("td", {}, el("a", { class: "mono", href: "/artifacts/" + a.id, text: a.id })),
                el("td", { text: a.kind + (a.env ? " · " + a.env : "") }),
                el("td", { class: "num" + (m.accuracy === best && best >= 0 && arts.length > 1 ? " best" : "") }, pct(m.accuracy),
                  a.beats_baseline === false ? el("span", { class: "badge bad", style: { marginLeft: "4px" }, title: baselineWarning(m), dataset: { testid: "below-baseline" }, text: "below majority" }) : null),
                el("td", { class: "num", text: fmt.fixed(m.macro_f1, 3) }),
                el("td", { class: "num", text: pct(m.baseline_accuracy) }),
                el("td", { class: "num", text: ms(m.latency_median_ms) }),
                el("td", { class: "num", text: ms(m.latency_p95_ms) }),
                el("td", { class: "small", text: fmt.date(a.created_at) }),
                el("td", {}, a.job_id ? el("a", { href: "/jobs/" + a.job_id, text: "#" + a.job_id }) : "–"),
                el("td", {}, el("a", { class: "btn small", href: "/api/artifacts/" + a.id + "/download", text: "zip" })));
            })))));
      }
    }
    setup();
  }

  // ------------------------------------------------------------------------------------------ /artifacts/{id}
  async function detailPage() {
    const id = page.artifact_id;
    let a;
    try { a = await api("GET", "/api/artifacts/" + id); } catch (err) { showError("a-error", err.message); return; }
    $("artifact-app").dataset.state = a.damaged ? "damaged" : "ready";
    $("a-kind").textContent = a.kind;
    $("a-sub").textContent = [a.name, a.project ? "project " + a.project : null].filter(Boolean).join(" · ");
    if (a.damaged) {
      showError("a-error", "This artifact fails its checks and cannot be used or downloaded: " + a.error);
      $("a-download").hidden = true;
    }
    const m = a.metrics || {};
    if (a.beats_baseline === false) {
      $("a-baseline").hidden = false;
      $("a-baseline").textContent = baselineWarning(m);
    }
    const stat = (label, value, hint) => el("div", { class: "card stat" }, el("span", { class: "label", text: label }),
      el("span", { class: "value", text: value }), hint ? el("span", { class: "hint", text: hint }) : null);
    $("a-stats").replaceChildren(
      stat("accuracy (" + (m.split || "test") + ")", pct(m.accuracy), "n = " + fmt.int(m.n) + " held-out frames"),
      stat("majority baseline", pct(m.baseline_accuracy), m.baseline_label ? "always " + m.baseline_label : ""),
      stat("macro F1", fmt.fixed(m.macro_f1, 3)),
      stat("latency per frame", ms(m.latency_median_ms), "median, batch 1, 1 thread; p95 " + ms(m.latency_p95_ms)));

    const full = a.metrics_full || {};
    const scores = full[m.split || "test"] || {};
    const per = scores.per_class || {};
    const pc = $("a-per-class").querySelector("tbody");
    pc.replaceChildren(el("tr", {}, ["label", "precision", "recall", "F1", "support"].map((h, i) => el("th", { class: i ? "num" : null, text: h }))));
    (a.classes || []).forEach((c, i) => {
      const r = per[c] || {};
      pc.appendChild(el("tr", {}, el("td", {}, el("span", { class: "chip", style: { "--chip": labelColor(i) }, text: c })),
        el("td", { class: "num", text: fmt.fixed(r.precision, 3) }), el("td", { class: "num", text: fmt.fixed(r.recall, 3) }),
        el("td", { class: "num", text: fmt.fixed(r.f1, 3) }), el("td", { class: "num", text: fmt.int(r.support) })));
    });

    const studies = [];
    if (full.data_efficiency) studies.push(table("Data efficiency (test accuracy by training images)", ["training images", "accuracy", "epochs"],
      full.data_efficiency.rows.map((r) => [fmt.int(r.train_images), r.accuracy === null ? "skipped" : pct(r.accuracy), r.epochs_run || "–"])));
    if (full.noise_robustness) studies.push(table("Noise robustness (Gaussian noise, seed " + full.noise_robustness.seed + ")", ["sigma", "accuracy", "change"],
      full.noise_robustness.rows.map((r) => [fmt.fixed(r.sigma, 2), pct(r.accuracy), r.delta === null ? "–" : fmt.signed(100 * r.delta, 1) + " pt"])));
    if (full.shots_study) studies.push(table("Exemplars per label", ["shots", "accuracy", "macro F1"],
      full.shots_study.map((r) => [r.shots, pct(r.accuracy), fmt.fixed(r.macro_f1, 3)])));
    if (studies.length) { $("a-studies").hidden = false; $("a-studies-body").replaceChildren(...studies); }

    const mp = $("a-mapping").querySelector("tbody");
    mp.replaceChildren(...Object.entries(a.mapping || {}).map(([k, v]) => el("tr", {}, el("td", { text: k }), el("td", { class: "mono", text: v }))));
    $("a-mapping-version").textContent = a.mapping_version ? "version " + a.mapping_version : "";

    if (a.has_confusion_png) {
      $("a-confusion-card").hidden = false;
      $("a-confusion").src = "/api/artifacts/" + id + "/confusion.png";
    }
    const rows = [["kind", a.kind], ["task", a.env || "not recorded"], ["snapshot", a.snapshot_id || "–"], ["snapshot hash", a.snapshot_hash || "–"],
      ["classes", (a.classes || []).join(" ")], ["size", fmt.int(a.size_bytes) + " bytes"], ["created", fmt.date(a.created_at)],
      ["code version", a.code_version || "–"], ["files", (a.files || []).join(", ")]];
    const det = $("a-details").querySelector("tbody");
    det.replaceChildren(...rows.map(([k, v]) => el("tr", {}, el("td", { text: k }), el("td", { class: k === "files" || k === "snapshot hash" ? "small mono" : null, text: String(v) }))),
      el("tr", {}, el("td", { text: "job" }), el("td", {}, a.job_id ? el("a", { href: "/jobs/" + a.job_id, text: "#" + a.job_id + (a.job ? " (" + a.job.kind + ")" : "") }) : "–")));
  }

  function baselineWarning(m) {
    return "Below its majority baseline: " + pct(m.accuracy) + " held-out accuracy against " + pct(m.baseline_accuracy) +
      " for always answering " + (m.baseline_label || "the most common label") + ". Its labels say nothing the majority answer " +
      "does not, so an adaptive rollout with it is not a test of DASIP; the Rollouts page never ticks it for you.";
  }

  function table(title, head, rows) {
    return el("div", { style: { marginBottom: "12px" } }, el("h3", { text: title }),
      el("table", { class: "table small" }, el("thead", {}, el("tr", {}, head.map((h, i) => el("th", { class: i ? "num" : null, text: h })))),
        el("tbody", {}, rows.map((r) => el("tr", {}, r.map((c, i) => el("td", { class: i ? "num" : null, text: String(c) })))))));
  }

  if ($("artifacts-app")) listPage();
  if ($("artifact-app")) detailPage();
})();
