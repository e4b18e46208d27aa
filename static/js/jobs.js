/* The jobs pages: /jobs (new-job form drawn from each kind's JSON schema in /api/jobs/kinds, workers, the live
 * job list) and /jobs/{id} (progress bar, live log polled with log_after, cancel, the result with metrics and
 * the confusion plot). */
(function () {
  "use strict";
  const { api, el, fmt, toast } = DASIP;
  const page = DASIP.pageData();
  const me = page.me || {};
  const $ = (id) => document.getElementById(id);
  const BADGE = { queued: "", running: "warn", succeeded: "ok", failed: "bad", cancelled: "" };
  const FIXED = ["project", "snapshot", "mapping"]; // fields with their own controls on the form

  function badge(status) {
    return el("span", { class: "badge status-badge " + (BADGE[status] || ""), text: status, dataset: { status: status } });
  }
  function progressBar(job) {
    const ok = job.status === "succeeded" ? " ok" : "";
    return el("div", { class: "bar" + ok }, el("i", { style: { width: (100 * (job.progress || 0)).toFixed(1) + "%" } }));
  }
  function canCancel(job) {
    return !job.finished && (me.is_admin || job.owner_id === me.id);
  }
  function pct(x) { return x === null || x === undefined ? "–" : fmt.pct(x, 1); }

  async function cancel(job, after) {
    try {
      await api("POST", "/api/jobs/" + job.id + "/cancel");
      toast(job.status === "queued" ? "Job " + job.id + " cancelled." : "Cancel requested: job " + job.id + " stops within seconds.", "ok");
    } catch (err) {
      toast(err.message, "error");
    }
    if (after) after();
  }

  // ------------------------------------------------------------------------------------------ /jobs
  function listPage() {
    let kinds = [];
    const kindSel = $("job-kind"), projSel = $("job-project"), snapSel = $("job-snapshot");

    // The form is drawn from each kind's JSON schema (its parameters' pydantic model): one widget per
    // property, chosen by its type; a null member of anyOf means "leave empty for the default". A property
    // marked "form": "advanced" goes under "More parameters".
    function widget(prop) {
      const options = (prop.anyOf || [prop]).filter((o) => o.type !== "null");
      const nullable = (prop.anyOf || []).some((o) => o.type === "null");
      const w = { nullable: nullable, def: prop.default === undefined ? null : prop.default, help: prop.description || "",
        advanced: prop.form === "advanced" };
      if (prop.form === false) return { ...w, kind: "skip" };
      const types = options.map((o) => (o.enum ? "enum" : o.type));
      const one = options.length === 1 ? options[0] : null;
      if (types.includes("array") && types.includes("boolean")) return { ...w, kind: "orbool" };
      if (one && one.enum) return { ...w, kind: "select", choices: one.enum };
      if (types.includes("enum") && types.includes("object")) return { ...w, kind: "select", choices: options.find((o) => o.enum).enum, nullable: true };
      if (one && one.type === "boolean") return { ...w, kind: "check" };
      if (one && (one.type === "integer" || one.type === "number")) {
        return { ...w, kind: "number", integer: one.type === "integer", min: one.minimum, max: one.maximum };
      }
      if (one && one.type === "array") return { ...w, kind: "list", numbers: ["integer", "number"].includes((one.items || {}).type) };
      if (types.includes("string")) return { ...w, kind: "text" };
      return { ...w, kind: "skip" }; // an object: the JSON box
    }

    function fields(k) {
      const props = (k.schema && k.schema.properties) || {};
      return Object.keys(props).filter((name) => !fixedHere(k, name))
        .map((name) => ({ name: name, w: widget(props[name]) })).filter((f) => f.w.kind !== "skip");
    }

    function fieldInput(name, w) {
      const id = "f-" + name;
      const text = (v) => (v === null || v === undefined ? "" : Array.isArray(v) ? v.join(",") : String(v));
      let input;
      if (w.kind === "select") {
        input = el("select", { id: id, name: name }, w.nullable || w.def === null ? el("option", { value: "", text: "default" }) : null,
          w.choices.map((c) => el("option", { value: c, text: c, selected: c === w.def })));
      } else if (w.kind === "check") {
        input = el("input", { id: id, name: name, type: "checkbox", checked: w.def === true });
      } else if (w.kind === "orbool") {
        input = el("select", { id: id, name: name },
          el("option", { value: "false", text: "off", selected: !w.def }),
          el("option", { value: "true", text: "the paper's", selected: w.def === true }));
      } else {
        const number = w.kind === "number";
        input = el("input", { id: id, name: name, type: number ? "number" : "text", step: number && !w.integer ? "any" : null,
          min: number && w.min !== undefined ? w.min : null, max: number && w.max !== undefined ? w.max : null,
          value: text(w.def), placeholder: w.nullable || w.def === null ? "default" : (w.kind === "list" ? "comma-separated" : null) });
      }
      return el("label", { class: "field", title: w.help }, el("span", { text: name.replace(/_/g, " ") }), input,
        w.help ? el("small", { text: w.help }) : null);
    }

    function has(k, name) { return Boolean(k.schema && k.schema.properties && k.schema.properties[name]); }
    // project and snapshot have their own selects; the mapping select too where a snapshot's labels decide it
    function fixedHere(k, name) { return name === "project" || name === "snapshot" || (name === "mapping" && FIXED.every((n) => has(k, n))); }

    function showKind() {
      const k = kinds.find((x) => x.kind === kindSel.value);
      const box = $("job-fields"), more = $("job-more-fields");
      box.replaceChildren();
      more.replaceChildren();
      $("job-more").hidden = true;
      if (!k) return;
      $("job-kind-help").textContent = k.description + (k.queue === "gpu" ? " Runs on a GPU worker when one is up, else on the CPU (slowly)." : "");
      // kinds without a project/snapshot/mapping (policy-train, rollout, calibrate) hide those controls
      FIXED.forEach((name) => { $("job-" + name).closest("label").hidden = !(name === "mapping" ? FIXED.every((n) => has(k, n)) : has(k, name)); });
      fields(k).forEach((f) => (f.w.advanced ? more : box).appendChild(fieldInput(f.name, f.w)));
      $("job-more").hidden = !more.children.length;
    }

    function readFields(k) {
      const out = {};
      fields(k).forEach(({ name, w }) => {
        const node = $("f-" + name);
        if (!node) return;
        let v;
        if (w.kind === "check") v = node.checked;
        else if (w.kind === "orbool") { v = node.value === "true"; if (!v && !w.def) return; }
        else if (w.kind === "number") {
          if (node.value === "") { if (w.nullable) v = null; else return; }
          else v = Number(node.value);
        } else if (w.kind === "list") {
          v = node.value.split(",").map((x) => x.trim()).filter(Boolean);
          if (!v.length) { if (w.nullable) v = null; else return; }
          else if (w.numbers) v = v.map(Number);
        } else if (w.kind === "select") { if (node.value === "") return; v = node.value; }
        else { if (node.value.trim() === "") return; v = node.value.trim(); }
        if (JSON.stringify(v) !== JSON.stringify(w.def)) out[name] = v;
      });
      return out;
    }

    async function loadSnapshots() {
      snapSel.replaceChildren(el("option", { value: "", text: "a new snapshot of the current labels" }));
      if (!projSel.value) return;
      try {
        const snaps = await api("GET", "/api/projects/" + encodeURIComponent(projSel.value) + "/snapshots");
        snaps.forEach((s) => snapSel.appendChild(el("option", { value: s.id, text: s.id + " · " + fmt.int(s.n_frames) + " frames · " + fmt.date(s.created_at) })));
      } catch (err) { /* only the new-snapshot choice */ }
    }

    async function setup() {
      try {
        kinds = await api("GET", "/api/jobs/kinds");
      } catch (err) { showError(err.message); return; }
      // kinds started elsewhere (imports: by the Import page) are not offered here
      kinds = kinds.filter((k) => k.form !== false);
      kinds.forEach((k) => kindSel.appendChild(el("option", { value: k.kind, text: k.title + " (" + k.kind + ")", selected: k.kind === "train-cnn" })));
      kindSel.addEventListener("change", showKind);
      showKind();
      try {
        const projects = await api("GET", "/api/projects");
        projects.forEach((p) => projSel.appendChild(el("option", { value: p.name, text: p.name, selected: p.name === page.chosen })));
      } catch (err) { /* empty select */ }
      projSel.addEventListener("change", loadSnapshots);
      loadSnapshots();
    }

    function showError(text) { $("job-error").textContent = text; $("job-error").hidden = !text; }

    $("job-form").addEventListener("submit", async (ev) => {
      ev.preventDefault();
      showError("");
      const k = kinds.find((x) => x.kind === kindSel.value);
      if (!k) return;
      const params = readFields(k);
      if (has(k, "snapshot") && snapSel.value) params.snapshot = snapSel.value;
      else if (has(k, "project") && projSel.value) params.project = projSel.value;
      if (fixedHere(k, "mapping")) params.mapping = $("job-mapping").value;
      const extra = $("job-extra").value.trim();
      if (extra) {
        let obj;
        try { obj = JSON.parse(extra); } catch (e) { showError("Other parameters: not valid JSON (" + e.message + ")"); return; }
        if (!obj || typeof obj !== "object" || Array.isArray(obj)) { showError("Other parameters: must be a JSON object"); return; }
        Object.assign(params, obj);
      }
      $("job-submit").disabled = true;
      try {
        const job = await api("POST", "/api/jobs", { kind: k.kind, params: params });
        window.location.assign("/jobs/" + job.id);
      } catch (err) {
        showError(err.message);
        $("job-submit").disabled = false;
      }
    });

    async function refresh() {
      try {
        const mine = $("only-mine").checked ? "&mine=true" : "";
        const [jobs, workers] = await Promise.all([api("GET", "/api/jobs?limit=100" + mine), api("GET", "/api/jobs/workers")]);
        const body = $("job-table").querySelector("tbody");
        body.replaceChildren();
        if (!jobs.length) body.appendChild(el("tr", {}, el("td", { colspan: 9, class: "empty", text: "No jobs yet." })));
        jobs.forEach((j) => body.appendChild(el("tr", { dataset: { job: j.id } },
          el("td", {}, el("a", { href: "/jobs/" + j.id, text: "#" + j.id })),
          el("td", { text: j.kind }),
          el("td", { text: j.project || "–" }),
          el("td", {}, badge(j.status)),
          el("td", {}, progressBar(j), el("span", { class: "small muted", text: pct(j.progress) })),
          el("td", { class: "small", text: j.status === "failed" ? (j.error || "").split("\n")[0] : j.message }),
          el("td", { text: j.owner || "cli" }),
          el("td", { class: "small", text: fmt.date(j.created_at) }),
          el("td", {}, canCancel(j) ? el("button", { class: "btn small danger", type: "button", text: "Cancel", onclick: () => cancel(j, refresh) }) : null))));
        const wb = $("worker-table").querySelector("tbody");
        wb.replaceChildren();
        if (!workers.length) wb.appendChild(el("tr", {}, el("td", { colspan: 5, class: "empty", text: "No worker is running: queued jobs wait." })));
        workers.forEach((w) => wb.appendChild(el("tr", {},
          el("td", { class: "mono", text: w.id }), el("td", { text: w.queues.join(", ") }), el("td", { class: "num", text: w.gpus }),
          el("td", { class: "num", text: w.running }),
          el("td", {}, el("span", { class: "badge " + (w.alive ? "ok" : "bad"), text: w.alive ? "alive" : "silent" })))));
        $("worker-hint").hidden = workers.some((w) => w.alive);  // how to start one, only while none is alive
        const gpu = workers.some((w) => w.alive && w.gpus > 0 && w.queues.includes("gpu"));
        $("queue-note").textContent = gpu ? "VLM jobs go to the GPU queue" : "no GPU worker: VLM jobs run on the CPU";
      } catch (err) {
        if (err.status !== 401) toast(err.message, "error");
      }
    }

    $("only-mine").addEventListener("change", refresh);
    setup();
    refresh();
    setInterval(() => { if (!document.hidden) refresh(); }, 1000 * (page.refresh_s || 3));
  }

  // ------------------------------------------------------------------------------------------ /jobs/{id}
  function detailPage() {
    const id = page.job_id;
    let logNext = 0;
    let shownResult = false;
    let timer = null;

    function line(l) {
      const t = l.at ? l.at.slice(11, 19) : "";
      return el("div", { class: l.level, dataset: { attempt: l.attempt } }, el("span", { class: "t", text: t + " " }), l.text);
    }

    function details(j) {
      const rows = [
        ["kind", j.kind], ["project", j.project || "–"], ["snapshot", j.snapshot_id || "–"], ["queue", j.queue],
        ["owner", j.owner || "cli"], ["attempts", j.attempts + " of " + j.max_attempts], ["worker", j.worker_id || "–"],
        ["created", fmt.date(j.created_at)], ["started", fmt.date(j.started_at)], ["finished", fmt.date(j.finished_at)],
      ];
      const body = $("j-details").querySelector("tbody");
      body.replaceChildren(...rows.map(([k, v]) => el("tr", {}, el("td", { text: k }), el("td", { text: String(v) }))),
        el("tr", {}, el("td", { text: "parameters" }), el("td", {}, el("pre", { class: "mono small", style: { margin: 0, whiteSpace: "pre-wrap" }, text: JSON.stringify(j.params, null, 1) }))));
    }

    async function showResult(j) {
      if (shownResult || j.status !== "succeeded") return;
      shownResult = true;
      const box = $("j-result-body");
      box.replaceChildren();
      $("j-result").hidden = false;
      if (!j.artifacts.length) {
        // rollout and calibration results have their own page: lead with it, the raw JSON stays below
        const target = j.result && j.result.page;
        if (typeof target === "string" && target.startsWith("/") && !target.startsWith("//")) {
          box.appendChild(el("p", {}, el("a", { class: "btn primary", href: target, dataset: { testid: "result-page" }, text: "Open the results page" })));
        }
        if (j.result && j.kind === "import" && j.result.project) {
          const proj = encodeURIComponent(j.result.project);
          box.appendChild(el("p", { class: "row" },
            el("a", { class: "btn primary", href: "/projects/" + proj + "/label", text: "Start labelling" }),
            el("a", { class: "btn", href: "/projects/" + proj, text: "Project " + j.result.project })));
        }
        if (j.result && j.result.policy && j.kind === "policy-train") {
          box.appendChild(el("p", {}, el("a", { class: "btn", href: "/rollouts", text: "Checkpoint " + j.result.policy + " on the Rollouts page" })));
        }
        box.appendChild(el("pre", { class: "mono small", text: JSON.stringify(j.result, null, 1) }));
        return;
      }
      for (const aid of j.artifacts) {
        let a;
        try { a = await api("GET", "/api/artifacts/" + aid); } catch (err) { box.appendChild(el("p", { class: "muted", text: aid + ": " + err.message })); continue; }
        const m = a.metrics || {};
        box.appendChild(el("div", { class: "grid cols-3", dataset: { artifact: aid } },
          el("div", { class: "stat" }, el("span", { class: "label", text: "accuracy (" + (m.split || "test") + ", n = " + fmt.int(m.n) + ")" }),
            el("span", { class: "value", dataset: { metric: "accuracy" }, text: pct(m.accuracy) })),
          el("div", { class: "stat" }, el("span", { class: "label", text: "majority baseline" }), el("span", { class: "value", text: pct(m.baseline_accuracy) }),
            el("span", { class: "hint", text: m.baseline_label ? "always " + m.baseline_label : "" })),
          el("div", { class: "stat" }, el("span", { class: "label", text: "latency per frame" }),
            el("span", { class: "value", text: m.latency_median_ms === null || m.latency_median_ms === undefined ? "–" : fmt.fixed(m.latency_median_ms, 2) + " ms" }),
            el("span", { class: "hint", text: "median, 1 thread; p95 " + fmt.fixed(m.latency_p95_ms, 2) + " ms" }))));
        box.appendChild(el("p", { class: "small muted", text: "macro F1 " + fmt.fixed(m.macro_f1, 3) + (m.val_accuracy !== undefined ? " · val accuracy " + pct(m.val_accuracy) : "") }));
        if (a.beats_baseline === false) {
          box.appendChild(el("div", { class: "alert warn", dataset: { testid: "artifact-baseline" }, text: "Below its majority baseline: " +
            pct(m.accuracy) + " against " + pct(m.baseline_accuracy) + " for always answering " + (m.baseline_label || "the most common label") +
            ". Its labels carry no information; the Rollouts page never ticks it for you." }));
        }
        if (a.has_confusion_png) box.appendChild(el("img", { class: "confusion", src: "/api/artifacts/" + aid + "/confusion.png", alt: "confusion matrix" }));
        box.appendChild(el("div", { class: "row", style: { marginTop: "10px" } },
          el("a", { class: "btn", href: "/artifacts/" + aid, text: "Artifact " + aid }),
          el("a", { class: "btn primary", href: "/api/artifacts/" + aid + "/download", text: "Download zip" })));
      }
    }

    async function poll() {
      let j;
      try {
        j = await api("GET", "/api/jobs/" + id + "?log_after=" + logNext);
      } catch (err) {
        if (err.status !== 401) { $("j-error").textContent = err.message; $("j-error").hidden = false; }
        timer = setTimeout(poll, 4000);
        return;
      }
      $("job-app").dataset.state = j.status;
      $("j-kind").textContent = j.kind;
      $("j-sub").textContent = [j.project ? "project " + j.project : null, j.snapshot_id, "queue " + j.queue].filter(Boolean).join(" · ");
      const st = $("j-status");
      st.className = "badge status-badge " + (BADGE[j.status] || "");
      st.textContent = j.status;
      st.dataset.status = j.status;
      $("j-message").textContent = j.message || j.status;
      $("j-percent").textContent = fmt.pct(j.progress || 0, 1);
      $("j-bar").style.width = (100 * (j.progress || 0)).toFixed(1) + "%";
      $("j-bar").parentElement.classList.toggle("ok", j.status === "succeeded");
      $("j-error").hidden = j.status !== "failed";
      if (j.status === "failed") $("j-error").textContent = "Failed: " + (j.error || "");
      const btn = $("j-cancel");
      btn.hidden = !canCancel(j);
      btn.disabled = j.cancel_requested;
      btn.textContent = j.cancel_requested ? "Cancelling…" : "Cancel";
      details(j);
      const log = $("j-log");
      (j.log || []).forEach((l) => log.appendChild(line(l)));
      logNext = j.log_next || logNext;
      if ($("j-follow").checked && j.log && j.log.length) log.scrollTop = log.scrollHeight;
      await showResult(j);
      const more = j.log && j.log.length >= 500;
      if (!j.finished || more) timer = setTimeout(poll, more ? 50 : 1500);
    }

    $("j-cancel").addEventListener("click", () => cancel({ id: id, status: "running" }, () => { clearTimeout(timer); poll(); }));
    poll();
  }

  if ($("jobs-app")) listPage();
  if ($("job-app")) detailPage();
})();
