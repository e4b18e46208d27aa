/* Machine suggestions of a project (researchers): the suggester artifact, when annotators see its label, the
 * queue order, active learning (retrain every N new consensus labels, with a committee of CNNs for the
 * disagreement order), and the least certain (or most disputed) frames. */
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

  let order = "uncertainty";  // what the table lists first: the queue order's measure

  function render(s) {
    $("g-artifact").value = s.artifact ? s.artifact.id : "";
    $("g-artifact-note").textContent = s.artifact
      ? s.suggestions + " of " + s.frames + " frames have a suggestion" + (s.computed_at ? " (computed " + fmt.date(s.computed_at) + ")" : "")
        + (s.artifact.committee > 1 ? "; its committee of " + s.artifact.committee + " CNNs gives " + s.with_disagreement + " a disagreement" : "; trained without a committee")
      : "No suggester: annotators see no machine label.";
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
  $("g-retrain").addEventListener("click", () => post("retrain", "Retraining the CNN (a job)."));
  load();
})();
