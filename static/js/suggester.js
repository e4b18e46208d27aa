/* Machine suggestions of a project (researchers): the suggester (an artifact, or the policy's difficulty labels
 * imported from a file), when annotators see its label, the queue order, active learning (retrain every N new
 * consensus labels, with a committee of CNNs for the disagreement order), and the least certain (or most
 * disputed) frames. */
(function () {
  "use strict";
  const { api, el, toast, fmt } = DASIP;
  const page = DASIP.pageData();
  const P = encodeURIComponent(page.project);
  const $ = (id) => document.getElementById(id);
  const app = $("suggester-app");

  function showError(message) { $("g-error").textContent = message; $("g-error").hidden = !message; }

  function jobText(job, what) {
    if (!job) return "";
    return what + " job " + job.id + ": " + job.status + (job.error ? " (" + job.error + ")" : "");
  }

  function difficultyText(d) {
    const known = [d.env ? "env " + d.env : "", d.cheap && d.costly ? d.cheap + " vs " + d.costly : "",
      d.share !== null ? "H: the top " + fmt.pct(d.share, 0) + " by gain" : d.threshold !== null ? "H: gain above " + d.threshold : ""].filter(Boolean);
    return "Suggesting: the policy's difficulty labels of " + (d.file || "a file") + (known.length ? " (" + known.join(", ") + ")" : "") +
      ": " + d.matched + " of " + d.rows + " rows matched a frame" + (d.unmapped ? ", " + d.unmapped + " not mapped" : "") + ".";
  }
  let order = "uncertainty";  // what the table lists first: the queue order's measure

  function render(s) {
    const difficulty = s.source === "difficulty" && s.difficulty;
    $("g-artifact").value = s.artifact ? s.artifact.id : "";
    $("g-artifact-note").textContent = s.artifact || difficulty
      ? s.suggestions + " of " + s.frames + " frames have a suggestion" + (s.computed_at ? " (computed " + fmt.date(s.computed_at) + ")" : "")
        + (!s.artifact ? "" : s.artifact.committee > 1 ? "; its committee of " + s.artifact.committee + " CNNs gives " + s.with_disagreement + " a disagreement" : "; trained without a committee")
      : "No suggester: annotators see no machine label.";
    $("d-state").textContent = difficulty ? difficultyText(s.difficulty) : "";
    $("d-detach").hidden = !difficulty;
    order = s.queue_order === "disagreement" ? "disagreement" : "uncertainty";
    $("g-committee").value = String(s.committee);
    $("g-display").value = s.display;
    $("g-order").value = s.queue_order;
    $("g-every").value = s.retrain_every === null ? "" : String(s.retrain_every);
    $("g-epochs").value = String(s.retrain_epochs);
    $("g-al-state").textContent = [
      s.consensus_labels + " consensus labels, " + s.new_since_retrain + " since the last retrain.",
      jobText(s.retrain_job, "Retrain"), jobText(s.suggest_job, "Suggestions"), s.message,
    ].filter(Boolean).join(" ");
  }

  async function loadArtifacts(state) {
    const list = await api("GET", "/api/artifacts");
    const select = $("g-artifact");
    const keep = state.artifact ? state.artifact.id : "";
    select.replaceChildren(el("option", { value: "", text: "none" }), ...list.map((a) => el("option", {
      value: a.id, text: a.name + " · " + a.classes.join(" ") + (a.metrics && a.metrics.accuracy !== null && a.metrics.accuracy !== undefined ? " · acc " + fmt.pct(a.metrics.accuracy, 0) : ""),
    })));
    if (keep && !list.some((a) => a.id === keep)) select.appendChild(el("option", { value: keep, text: keep }));
    select.value = keep;
  }

  async function loadTable() {
    const data = await api("GET", "/api/projects/" + P + "/suggestions?limit=30&order=" + order);
    $("g-table-title").textContent = order === "disagreement" ? "Most disputed frames" : "Least certain frames";
    const body = $("g-table").querySelector("tbody");
    body.replaceChildren(...data.suggestions.map((s) => el("tr", { "data-frame": s.frame_id },
      el("td", {}, el("img", { src: "/api/frames/" + encodeURIComponent(s.frame_id) + "/image", alt: "", class: "thumb-img", style: { width: "48px" } }), " " + s.frame_id),
      el("td", {}, el("span", { class: "machine-chip", text: "machine: " + s.label })),
      el("td", { text: fmt.pct(s.confidence, 0) }), el("td", { text: fmt.fixed(s.margin, 2) }),
      el("td", { text: s.disagreement === null ? "–" : fmt.fixed(s.disagreement, 3) }),
      el("td", { text: s.consensus || "–" }))));
    $("g-count").textContent = !data.suggestions.length ? "No suggestions yet." : order === "disagreement"
      ? "Most disputed by the committee first (what the disagreement order serves)."
      : "Most uncertain first (what the active-learning orders serve).";
  }

  async function load() {
    try {
      const state = await api("GET", "/api/projects/" + P + "/suggester");
      await loadArtifacts(state);
      render(state);
      await loadTable();
      app.dataset.state = "ready";
    } catch (err) {
      if (err.status !== 401) showError(err.message);
      app.dataset.state = "error";
    }
  }

  $("suggester-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    showError("");
    const every = $("g-every").value.trim();
    const body = { artifact: $("g-artifact").value || null, display: $("g-display").value, queue_order: $("g-order").value,
      retrain_every: every === "" ? null : Number(every), retrain_epochs: Number($("g-epochs").value) || 30,
      committee: Number($("g-committee").value) || 1 };
    try {
      render(await api("PUT", "/api/projects/" + P + "/suggester", body));
      toast("Saved.", "ok", 1500);
      app.dataset.state = "saved";
      loadTable();
    } catch (err) {
      if (err.status !== 401) showError(err.message);
    }
  });
  async function post(path, done) {
    showError("");
    try { render(await api("POST", "/api/projects/" + P + "/suggester/" + path)); toast(done, "ok", 2000); } catch (err) {
      if (err.status !== 401) showError(err.message);
    }
  }
  $("g-refresh").addEventListener("click", () => post("refresh", "Computing the suggestions (a job)."));

  // "C+=P, C-=C" -> {"C+": "P", "C-": "C"}; empty: null (the server's default L -> L, H -> H).
  function parseMap(text) {
    const parts = text.split(/[\s,]+/).filter(Boolean);
    if (!parts.length) return null;
    const out = {};
    parts.forEach((p) => {
      const m = /^([^=]+)=([^=]+)$/.exec(p);
      if (!m) throw new Error("Map: " + JSON.stringify(p) + " is not KEY=LETTER (e.g. C+=P)");
      out[m[1].toUpperCase()] = m[2].toUpperCase();
    });
    return out;
  }
  // Only the fields the server reads are sent, so a large labels file fits the request limit.
  function difficultyBody(doc, name) {
    const rows = Array.isArray(doc.rows) ? doc.rows.map((r) => ({ episode_name: r.episode_name, step: r.step, label: r.label,
      soft_H: r.soft_H, phase_budget: r.phase_budget })) : doc.rows;
    return { format: doc.format, format_version: doc.format_version, env: doc.env, store: doc.store,
      checkpoint: doc.checkpoint, measure: doc.measure, rule: doc.rule, rows: rows, file: name };
  }
  $("difficulty-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    showError("");
    const file = $("d-file").files[0];
    if (!file) { showError("Choose a labels file (OUT.json of dasip difficulty label)."); return; }
    let body;
    try {
      let doc;
      try { doc = JSON.parse(await file.text()); } catch (_) { throw new Error(file.name + ": not a JSON labels file (choose OUT.json, not OUT.csv)"); }
      if (!doc || typeof doc !== "object") throw new Error(file.name + ": not a JSON labels file");
      body = difficultyBody(doc, file.name);
      const map = parseMap($("d-map").value);
      if (map) body.map = map;
    } catch (err) { showError(err.message); return; }
    try {
      const res = await api("POST", "/api/projects/" + P + "/suggester/difficulty", body);
      render(res.suggester);
      toast(res.written + " frames get the policy's difficulty label (" + res.unmatched + " rows matched no frame).", "ok", 3000);
      app.dataset.state = "imported";
      loadTable();
    } catch (err) {
      if (err.status !== 401) showError(err.message);
    }
  });
  $("d-detach").addEventListener("click", async () => {
    showError("");
    try {
      render(await api("DELETE", "/api/projects/" + P + "/suggester/difficulty"));
      toast("Difficulty labels detached.", "ok", 1500);
      loadTable();
    } catch (err) {
      if (err.status !== 401) showError(err.message);
    }
  });
  $("g-retrain").addEventListener("click", () => post("retrain", "Retraining the CNN (a job)."));
  load();
})();
