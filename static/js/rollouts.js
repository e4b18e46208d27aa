/* The runtime pages: /rollouts (start a rollout, a calibration or a policy training; runs; checkpoints) and
 * /rollouts/{job id} (progress until done, then the paper's two tables, NFE, classifier share, plots, videos,
 * seeds/config/code version and downloads; a calibration's evidence). Everything comes from the JSON API. */
(function () {
  "use strict";
  const { api, el, fmt, toast } = DASIP;
  const page = DASIP.pageData();
  const $ = (id) => document.getElementById(id);
  const BADGE = { queued: "", running: "warn", succeeded: "ok", failed: "bad", cancelled: "" };
  // the forms' inputs -> the job kinds' parameters: choices, defaults and bounds come from their JSON schema
  const FROM_SCHEMA = {
    rollout: { "r-episodes": "episodes", "r-seed": "seed", "r-sample-seeds": "inference_seeds", "r-vector": "vector",
      "r-smoothing": "smoothing", "r-hold": "hold", "r-confidence": "confidence_threshold", "r-max-steps": "max_steps",
      "r-action-steps": "action_steps", "r-escalate": "escalate", "r-escalate-triple": "escalate_triple",
      "r-shards": "shards" },
    calibrate: { "c-seed": "seed", "c-episodes": "episodes", "c-tolerance": "tolerance", "c-min-share": "min_share",
      "c-margin-se": "margin_se", "c-backoff-slack": "backoff_slack", "c-vector": "vector", "c-max-steps": "max_steps",
      "c-action-steps": "action_steps", "c-grid": "grid", "c-shards": "shards" },
    "policy-train": { "t-obs": "obs_type", "t-interpolant": "interpolant", "t-target": "target", "t-epochs": "epochs", "t-seed": "seed" },
  };
  const dash = (x) => x === null || x === undefined;
  const num = (x, d) => (dash(x) ? "–" : fmt.fixed(x, d));
  const pct = (x, d) => (dash(x) ? "–" : fmt.pct(x, d === undefined ? 1 : d));
  const fold = (x) => (dash(x) ? "–" : fmt.fixed(x, 2) + "×");

  function showError(id, text) { $(id).textContent = text || ""; $(id).hidden = !text; }
  function badge(status) {
    return el("span", { class: "badge " + (BADGE[status] || ""), text: status, dataset: { status: status } });
  }
  function intOrNull(id) { const v = $(id).value.trim(); return v === "" ? null : Number(v); }
  function intList(text) { return text.split(",").map((s) => s.trim()).filter(Boolean).map(Number); }
  function strList(text) { return text.split(",").map((s) => s.trim()).filter(Boolean); }

  // ------------------------------------------------------------------------------------------ /rollouts
  function listPage() {
    // Start: the button shows a spinner and stays disabled until the job page opens (a second click or Enter
    // while the request is out does nothing); a refusal gives the button back with the API's message
    function setBusy(btn, on) {
      if (on) {
        btn.dataset.label = btn.textContent;
        btn.replaceChildren(el("span", { class: "spinner", "aria-hidden": "true" }), "Starting…");
      } else if (btn.dataset.label) {
        btn.textContent = btn.dataset.label;
      }
      btn.disabled = on;
      btn.setAttribute("aria-busy", on ? "true" : "false");
    }
    async function submit(kind, params, errId, go, form) {
      const btn = form.querySelector("[type=submit]");
      if (btn.disabled) return;
      showError(errId, "");
      setBusy(btn, true);
      try {
        const job = await api("POST", "/api/jobs", { kind: kind, params: params });
        window.location.assign(go(job.id));
      } catch (err) { showError(errId, err.message); setBusy(btn, false); }
    }

    function policyOptions(sel, policies) {
      sel.replaceChildren();
      if (!policies.length) sel.appendChild(el("option", { value: "", text: "no checkpoint yet: train or import one" }));
      policies.forEach((p) => sel.appendChild(el("option", { value: p.id,
        text: p.id + " · " + (p.config.task || "?") + " " + (p.config.obs_type || "") + " · " + p.name })));
    }

    function fillFromSchema(kinds) {
      Object.entries(FROM_SCHEMA).forEach(([kind, inputs]) => {
        const k = kinds.find((x) => x.kind === kind);
        const props = (k && k.schema && k.schema.properties) || {};
        Object.entries(inputs).forEach(([id, name]) => {
          const node = $(id), prop = props[name];
          if (!node || !prop) return;
          const one = (prop.anyOf || [prop]).find((o) => o.type !== "null") || prop;
          if (prop.description) node.title = prop.description;
          const def = prop.default === undefined || prop.default === null ? "" : prop.default;
          if (node.tagName === "SELECT") {
            node.replaceChildren(...(one.enum || []).map((c) => el("option", { value: c, text: c, selected: c === def })));
            return;
          }
          if (one.minimum !== undefined) node.min = one.minimum;
          if (one.maximum !== undefined) node.max = one.maximum;
          node.value = Array.isArray(def) ? def.join(",") : String(def);
        });
      });
      // the modes offered (the field's choices) and those ticked (its default): frontier is offered, not ticked
      const modes = (((kinds.find((x) => x.kind === "rollout") || {}).schema || {}).properties || {}).modes;
      const ticked = (modes && modes.default ? modes.default : "max").split(",");
      return { offered: (modes && modes.choices) || ticked, ticked: ticked };
    }

    async function setup() {
      let policies = [], artifacts = [], stores = [], kinds = [], defaults = null;
      try {
        [policies, artifacts, stores, kinds, defaults] = await Promise.all([api("GET", "/api/policies"), api("GET", "/api/artifacts"),
          api("GET", "/api/policies/datasets"), api("GET", "/api/jobs/kinds"), api("GET", "/api/rollouts/defaults")]);
      } catch (err) { toast(err.message, "error"); }
      const MODES = fillFromSchema(kinds);
      policyOptions($("r-policy"), policies);
      policyOptions($("c-policy"), policies);
      const box = $("r-classifiers");
      box.replaceChildren();
      if (!artifacts.length) box.appendChild(el("span", { class: "small muted", text: "no classifier artifacts yet (Jobs page)" }));
      box.appendChild(el("span", { id: "r-classifiers-none", class: "small muted", hidden: true }));
      // name first (people pick by it), then kind, task and test accuracy; the id stays in the tooltip
      const artText = (a) => (a.name || a.id) + " · " + a.kind + (a.env ? " · " + a.env : "");
      const scores = (m) => (m && !dash(m.accuracy) ? " (test accuracy " + pct(m.accuracy, 0) +
        (dash(m.baseline_accuracy) ? "" : " vs majority " + pct(m.baseline_accuracy, 0)) + ")" : "");
      artifacts.forEach((a) => box.appendChild(el("label", { title: a.id, dataset: { env: a.env || "", beats: String(a.beats_baseline) } },
        el("input", { type: "checkbox", value: a.id, dataset: { artifact: a.id } }),
        " " + artText(a) + scores(a.metrics),
        a.beats_baseline === false ? el("span", { class: "badge bad", style: { marginLeft: "4px" }, dataset: { testid: "below-baseline" },
          title: "its held-out accuracy is not above always answering " + ((a.metrics || {}).baseline_label || "the majority label") + ": its labels carry no information",
          text: "below majority baseline" }) : null)));
      const csel = $("c-classifier");
      csel.replaceChildren();
      if (!artifacts.length) csel.appendChild(el("option", { value: "", text: "no classifier artifact yet: train one on the Jobs page" }));
      if (artifacts.length) csel.appendChild(el("option", { value: "", text: "choose a classifier artifact", dataset: { placeholder: "1" } }));
      artifacts.forEach((a) => csel.appendChild(el("option", { value: a.id, title: a.id, dataset: { env: a.env || "", beats: String(a.beats_baseline) },
        text: artText(a) + " · mapping v" + a.mapping_version + (a.beats_baseline === false ? " · below majority baseline" : "") })));
      let chosenByHand = false;
      csel.addEventListener("change", () => { chosenByHand = true; });
      const taskOf = (sel) => { const p = policies.find((x) => x.id === sel.value); return p ? p.config.task || "" : ""; };
      const fitsTask = (node, task) => !task || !node.dataset.env || node.dataset.env === task;
      // a classifier learned on another task's frames is refused by the server: offer only those that fit the
      // chosen checkpoint (artifacts of unknown task stay); tick what the server's defaults pre-select (the
      // newest that beats its majority baseline, never one that does not) and their calibrated mapping
      const fitRollout = async () => {
        const task = taskOf($("r-policy")), asked = $("r-policy").value;
        let d = null;
        if (asked) {
          try { d = await api("GET", "/api/rollouts/defaults?policy=" + encodeURIComponent(asked)); }
          catch (err) { toast(err.message, "error"); }
          if ($("r-policy").value !== asked) return;  // another checkpoint was chosen meanwhile
        }
        const pick = new Set((d && d.classifiers) || []);
        let fitting = 0;
        box.querySelectorAll("label[data-env]").forEach((lab) => {
          const input = lab.querySelector("input");
          const fits = fitsTask(lab, task);
          lab.hidden = !fits;
          input.disabled = !fits;
          input.checked = fits && pick.has(input.value);
          if (fits) fitting += 1;
        });
        const none = $("r-classifiers-none");
        none.hidden = fitting > 0 || !artifacts.length;
        none.textContent = "no classifier artifact for " + (task || "this task") + " yet (train one on the Jobs page): the adaptive mode needs one";
        applyMapping(d);
        $("rollout-form").dataset.defaultsFor = asked;  // the ticks and the mapping are this checkpoint's
        scheduleEstimate();
      };
      // the first artifact of the checkpoint's task that beats its majority baseline; never one that does not
      // (those stay selectable by hand, marked)
      const fitCalibrate = () => {
        const task = taskOf($("c-policy"));
        let pick = null;
        [...csel.options].forEach((o) => {
          if (o.dataset.placeholder) return;
          const fits = fitsTask(o, task);
          o.hidden = !fits; o.disabled = !fits;
          if (fits && o.dataset.beats !== "false" && pick === null) pick = o.value;
        });
        const cur = csel.selectedOptions[0];
        if (!cur || cur.disabled || cur.dataset.placeholder || (cur.dataset.beats === "false" && !chosenByHand)) {
          csel.value = pick === null ? "" : pick;
        }
      };
      const start = defaults || {};
      if (start.policy && policies.some((p) => p.id === start.policy)) $("r-policy").value = start.policy;
      if (start.episodes) $("r-episodes").value = start.episodes;
      if (start.vector) $("r-vector").value = start.vector;
      $("r-video-episodes").value = start.video_episodes || 0;
      const ticked = start.modes ? start.modes.split(",") : MODES.ticked;
      $("r-modes").replaceChildren(...MODES.offered.map((m) => el("label", {}, el("input", { type: "checkbox", value: m, checked: ticked.includes(m), title: m === "frontier" ? "every triple of the frontier grid (12 uniform budgets, and max): slow" : null }), " " + m)));
      $("r-policy").addEventListener("change", fitRollout);
      $("c-policy").addEventListener("change", fitCalibrate);
      box.addEventListener("change", keepMapping);
      fitRollout();
      fitCalibrate();
      const tbox = $("t-datasets");
      tbox.replaceChildren();
      const usable = stores.filter((s) => s.trainable);
      if (!usable.length) tbox.appendChild(el("span", { class: "small muted", text: "no episode store with states and actions in the data dir" }));
      usable.forEach((s, i) => tbox.appendChild(el("label", {}, el("input", { type: "checkbox", value: s.name, checked: i === 0 }),
        " " + s.name + " (" + (s.env || "?") + ", " + fmt.int(s.episodes) + " episodes" + (s.project ? ", " + s.project : "") + ")")));
      const tb = $("ro-policies").querySelector("tbody");
      tb.replaceChildren();
      if (!policies.length) tb.appendChild(el("tr", {}, el("td", { colspan: 7, class: "empty", text: "No checkpoints: train one here, or `dasip policy import PATH`." })));
      policies.forEach((p) => tb.appendChild(el("tr", { dataset: { policy: p.id } },
        el("td", { class: "mono", text: p.id }), el("td", { text: p.name }), el("td", { text: p.config.task || "–" }),
        el("td", { text: p.config.obs_type || "–" }), el("td", { text: (p.config.interpolant || "?") + " / " + (p.config.target || "?") }),
        el("td", {}, p.job_id ? el("a", { href: "/jobs/" + p.job_id, text: "job " + p.job_id }) : el("span", { text: p.source + (p.read_only ? " (read-only)" : "") })),
        el("td", { class: "small", text: fmt.date(p.created_at) }))));
    }

    // the mapping: the calibrated one for the chosen checkpoint and classifier when the server knows one
    let calib = null;
    function applyMapping(d) {
      const sel = $("r-mapping");
      [...sel.querySelectorAll("option[data-calibrated]")].forEach((o) => o.remove());
      sel.options[0].textContent = "the artifact's";
      calib = d && d.calibration ? d.calibration : null;
      const note = [];
      if (calib && calib.mapping) {
        sel.insertBefore(el("option", { value: "calibrated", text: "calibrated for this checkpoint", dataset: { calibrated: "1" } }), sel.options[0]);
        sel.value = "calibrated";
      } else if (calib) {
        sel.options[0].textContent = "the artifact's (calibrated, version " + calib.mapping_version + ")";
        sel.value = "";
      } else {
        sel.value = "";
      }
      if (calib) {
        note.push("Calibrated mapping: " + calib.text + ".");
        if (calib.mapping) note.push(Object.entries(calib.mapping).map(([k, v]) => k + " → " + v).join(", ") + ".");
        if (calib.max_triple) note.push("Max is the mapping's costliest triple unless set; the calibration compared with " + calib.max_triple + " (slower).");
      }
      ((d && d.notes) || []).forEach((n) => note.push(n.charAt(0).toUpperCase() + n.slice(1) + "."));
      $("r-mapping-note").textContent = note.join(" ");
      if (d && d.flagged && d.flagged.length) {
        $("r-mapping-note").appendChild(el("div", { class: "warn", dataset: { testid: "flagged-note" },
          text: d.flagged.length + " classifier(s) of this task do not beat their majority baseline and are not ticked: " + d.flagged.map((f) => f.name).join(", ") }));
      }
    }
    function keepMapping() {
      // the calibrated mapping belongs to its artifact: without that artifact ticked, use each artifact's own
      const sel = $("r-mapping");
      if (!calib || !calib.mapping) return;
      const ticked = [...$("r-classifiers").querySelectorAll("input:checked")].map((i) => i.value);
      const opt = sel.querySelector("option[data-calibrated]");
      if (opt) opt.disabled = !ticked.includes(calib.artifact);
      if (opt && opt.disabled && sel.value === "calibrated") sel.value = "";
    }

    // the rollout form's params (the same for Start and for the estimate); a missing checkpoint throws
    function rolloutParams() {
      if (!$("r-policy").value) throw new Error("Choose a policy checkpoint first: train one here (Train a policy) or `dasip policy import PATH`.");
      const classifiers = [...$("r-classifiers").querySelectorAll("input:checked")].map((i) => i.value);
      const modes = [...$("r-modes").querySelectorAll("input:checked")].map((i) => i.value)
        .filter((m) => classifiers.length || m !== "adaptive");
      strList($("r-fixed").value).forEach((t) => modes.push("fixed:" + t));
      const params = { policy: $("r-policy").value, classifiers: classifiers, modes: modes.join(","),
        episodes: Number($("r-episodes").value), seed: Number($("r-seed").value), inference_seeds: intList($("r-sample-seeds").value),
        vector: Number($("r-vector").value), smoothing: $("r-smoothing").value, hold: Number($("r-hold").value) };
      const conf = intOrNull("r-confidence"); if (conf !== null) params.confidence_threshold = conf;
      const steps = intOrNull("r-max-steps"); if (steps !== null) params.max_steps = steps;
      const act = intOrNull("r-action-steps"); if (act !== null) params.action_steps = act;
      // one video setting: N episode videos per mode, 0 none
      const vids = intOrNull("r-video-episodes");
      params.video_episodes = vids === null ? 0 : vids;
      params.video = params.video_episodes !== 0;
      const mapping = $("r-mapping").value;
      if (mapping === "calibrated" && calib && calib.mapping) params.mapping = calib.mapping;
      else if (mapping) params.mapping = mapping;
      if ($("r-max-triple").value.trim()) params.max_triple = $("r-max-triple").value.trim();
      const shards = intOrNull("r-shards"); if (shards !== null) params.shards = shards;
      if ($("r-escalate").value.trim()) params.escalate = $("r-escalate").value.trim();
      if ($("r-escalate-triple").value.trim()) params.escalate_triple = $("r-escalate-triple").value.trim();
      return params;
    }

    // the run-time estimate, asked again (debounced) whenever the form changes; a late answer is dropped
    let estTimer = null, estSeq = 0;
    function scheduleEstimate() {
      clearTimeout(estTimer);
      $("r-estimate").classList.add("stale");
      estTimer = setTimeout(estimate, 350);
    }
    async function estimate() {
      const box = $("r-estimate"), seq = ++estSeq;
      let params;
      try { params = rolloutParams(); } catch (err) { box.replaceChildren(el("span", { class: "muted", text: err.message })); box.classList.remove("stale"); return; }
      let e;
      try { e = await api("POST", "/api/rollouts/estimate", { params: params }); } catch (err) {
        if (seq !== estSeq) return;
        box.classList.remove("stale");
        box.dataset.seconds = "";
        box.replaceChildren(el("span", { class: "warn", dataset: { testid: "estimate-error" }, text: "Cannot estimate: " + err.message }));
        return;
      }
      if (seq !== estSeq) return;
      box.classList.remove("stale");
      box.dataset.seconds = String(e.seconds);
      const c = e.costs;
      const src = (name, cost, unit) => el("li", {}, name + ": " + fmt.fixed(cost.value, 2) + unit + " — " + cost.source);
      box.replaceChildren(
        el("div", {}, "Estimated run time: ", el("strong", { dataset: { testid: "estimate-text" }, text: e.text }),
          el("span", { class: "muted", text: " (" + fmt.int(Math.round(e.seconds)) + " s; " + e.note + ")" })),
        el("details", { dataset: { testid: "estimate-details" } }, el("summary", { text: "How this is computed" }),
          el("p", { class: "small", text: e.formula + "." }),
          table(["Mode", "Runs", "Calls / episode", "NFE / call", "Policy (s)", "Classifier (s)", "Simulator (s)", "Videos (s)", "Total (s)"],
            e.modes.map((m) => ({ dataset: { mode: m.mode }, cells: [m.title, String(m.runs), num(m.calls_per_episode, 1), num(m.nfe_per_call, 1),
              num(m.policy_s, 1), num(m.classifier_s, 1), num(m.sim_s, 1), num(m.video_s, 1), num(m.seconds, 1)] })), { id: "r-estimate-table" }),
          el("ul", { class: "small" }, src("policy per NFE", c.policy_ms_per_nfe, " ms"), src("calls per episode", c.calls_per_episode, ""),
            src("simulator per step", c.sim_ms_per_step, " ms"), src("video per step", c.video_ms_per_step, " ms"), src("start-up and result files", c.overhead_s, " s"),
            ...Object.entries(c.classifier_ms_per_call).map(([a, v]) => src("classifier " + a + " per call (with its frame)", v, " ms"))),
          el("p", { class: "small muted", text: "NFE per call of the label-driven modes: " + (e.modes.filter((m) => m.nfe_source !== "the triple's NFE").map((m) => m.title + ": " + m.nfe_source).join("; ") || "none in this run") + "." })));
    }

    $("rollout-form").addEventListener("input", scheduleEstimate);
    $("rollout-form").addEventListener("change", scheduleEstimate);
    $("rollout-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      let params;
      try { params = rolloutParams(); } catch (err) { showError("r-error", err.message); return; }
      submit("rollout", params, "r-error", (id) => "/rollouts/" + id, $("rollout-form"));
    });
    $("calibrate-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      if (!$("c-policy").value) { showError("c-error", "Choose a policy checkpoint first: train one (Train a policy) or `dasip policy import PATH`."); return; }
      if (!$("c-classifier").value) { showError("c-error", "Choose a classifier artifact first: none fits this checkpoint's task yet; train one on the Jobs page."); return; }
      const params = { policy: $("c-policy").value, classifier: $("c-classifier").value, seed: Number($("c-seed").value),
        episodes: Number($("c-episodes").value), tolerance: Number($("c-tolerance").value), vector: Number($("c-vector").value),
        min_share: Number($("c-min-share").value || 0), margin_se: Number($("c-margin-se").value || 0), dry_run: $("c-dry-run").checked };
      const slack = intOrNull("c-backoff-slack"); if (slack !== null) params.backoff_slack = slack;
      const steps = intOrNull("c-max-steps"); if (steps !== null) params.max_steps = steps;
      const act = intOrNull("c-action-steps"); if (act !== null) params.action_steps = act;
      const grid = strList($("c-grid").value); if (grid.length) params.grid = grid;
      const shards = intOrNull("c-shards"); if (shards !== null) params.shards = shards;
      submit("calibrate", params, "c-error", (id) => "/rollouts/" + id, $("calibrate-form"));
    });
    $("train-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      const params = { datasets: [...$("t-datasets").querySelectorAll("input:checked")].map((i) => i.value),
        obs_type: $("t-obs").value, interpolant: $("t-interpolant").value, target: $("t-target").value,
        epochs: Number($("t-epochs").value), seed: Number($("t-seed").value) };
      if ($("t-name").value.trim()) params.name = $("t-name").value.trim();
      submit("policy-train", params, "t-error", (id) => "/jobs/" + id, $("train-form"));
    });

    async function refresh() {
      let runs;
      try { runs = await api("GET", "/api/rollouts?limit=100"); } catch (err) { if (err.status !== 401) toast(err.message, "error"); return; }
      const body = $("ro-runs").querySelector("tbody");
      body.replaceChildren();
      if (!runs.length) body.appendChild(el("tr", {}, el("td", { colspan: 8, class: "empty", text: "No runs yet." })));
      runs.forEach((j) => {
        const href = j.kind === "policy-train" ? "/jobs/" + j.id : "/rollouts/" + j.id;
        body.appendChild(el("tr", { dataset: { job: j.id } },
          el("td", {}, el("a", { href: href, text: "#" + j.id })), el("td", { text: j.kind }), el("td", {}, badge(j.status)),
          el("td", {}, el("div", { class: "bar" + (j.status === "succeeded" ? " ok" : "") }, el("i", { style: { width: (100 * (j.progress || 0)).toFixed(1) + "%" } }))),
          el("td", { class: "small", text: j.status === "failed" ? (j.error || "").split("\n")[0] : j.message }),
          el("td", { text: j.owner || "cli" }), el("td", { class: "small", text: fmt.date(j.created_at) }),
          el("td", {}, j.status === "succeeded" ? el("a", { class: "btn small", href: href, text: j.kind === "policy-train" ? "Job" : "Result" }) : null)));
      });
    }

    setup();
    refresh();
    setInterval(() => { if (!document.hidden) refresh(); }, 1000 * (page.refresh_s || 3));
  }

  // ------------------------------------------------------------------------------------------ /rollouts/{id}
  function table(head, rows, opts) {
    return el("table", Object.assign({ class: "table small" }, opts || {}),
      el("thead", {}, el("tr", {}, head.map((h, i) => el("th", { class: i ? "num" : null, text: h })))),
      el("tbody", {}, rows.map((r) => el("tr", { dataset: r.dataset || {} }, r.cells.map((c, i) => el("td", { class: i ? "num" : null, text: c }))))));
  }
  function pm(x, sd, d) { return dash(x) ? "–" : fmt.fixed(x, d) + (dash(sd) ? "" : " ± " + fmt.fixed(sd, d)); }
  function card(title, ...children) { return el("div", { class: "card", style: { marginTop: "16px" } }, el("h2", { text: title }), ...children); }
  function kv(rows) {
    return el("table", { class: "table small kv" }, el("tbody", {}, rows.map(([k, v]) => el("tr", {}, el("td", { text: k }),
      el("td", {}, typeof v === "string" || v instanceof Node ? v : el("pre", { class: "mono small", style: { margin: 0, whiteSpace: "pre-wrap" }, text: JSON.stringify(v, null, 1) }))))));
  }
  // The execution horizon, a triple's fourth element: "T@N" executes N actions a call, a bare T the run's
  // default (its action_steps, else the checkpoint's). `dflt`: that default, when the result says it.
  const bareTriple = (t) => String(t).split("@")[0];
  function horizon(t, dflt) {
    if (!t) return "by label";
    const n = String(t).split("@")[1];
    return n ? n : (dash(dflt) ? "default" : dflt + " (default)");
  }
  function mappingTable(mapping, dflt, id) {
    return table(["Label", "Triple", "Actions / call"], Object.entries(mapping || {}).map(([lab, t]) => ({ dataset: { label: lab },
      cells: [lab, bareTriple(t), horizon(t, dflt)] })), { id: id, "data-testid": id });
  }
  function labelChips(hist) {
    const total = Object.values(hist || {}).reduce((a, b) => a + b, 0);
    return Object.entries(hist || {}).map(([k, v]) => k + " " + (total ? Math.round(100 * v / total) : 0) + "%").join(", ") || "–";
  }

  function renderRollout(v, id) {
    const s = v.summary.modes;
    const order = v.summary.order;
    const box = $("ro-result");
    const dflt = (v.config && v.config.action_steps) || (v.checkpoint && v.checkpoint.action_steps);
    $("ro-sub").textContent = [v.env, "policy " + v.policy, v.classifiers.map((c) => c.name + " = " + c.artifact).join(", ") || "no classifier",
      fmt.int(v.seeds.env.length) + " episodes × " + v.seeds.sample_seeds.length + " inference seed(s)", "code " + v.code_version].join(" · ");
    const time = table(["Mode", "Compute (s)", "Policy (s)", "Classifier + frames (s)", "Fold vs max (time)", "NFE / episode", "NFE / call",
      "Fold vs max (NFE)", "Policy ms / call", "Classifier share of cycle"], order.map((n) => {
      const m = s[n], f = m.fold_vs_max || {};
      const clf = dash(m.classifier_s_total) ? null : m.classifier_s_total + (m.frame_s_total || 0);
      return { dataset: { mode: n }, cells: [m.title, pm(m.compute_s_total, m.compute_s_total_sd, 2), num(m.policy_s_total, 2), num(clf, 3),
        n === "max" ? "1×" : fold(f.compute_s), num(m.nfe_per_episode, 0), num(m.nfe_per_call, 1), n === "max" ? "1×" : fold(f.nfe),
        num(m.policy_ms_per_call, 1), pct(m.classifier_share)] };
    }), { id: "ro-time-table", "data-testid": "time-table" });
    const pusht = v.env === "pusht";
    const paired = (p) => p ? [fmt.signed(p.ci95_points[0], 1) + " to " + fmt.signed(p.ci95_points[1], 1),
      p.only_this + " / " + p.only_reference + " (p " + (p.mcnemar_p < 0.01 ? p.mcnemar_p.toExponential(1) : fmt.fixed(p.mcnemar_p, 2)) + ")"] : ["–", "–"];
    const succ = table(["Mode", "Success", "95% CI", "Diff vs max (points)", "Paired 95% CI of diff", "Won / lost vs max"].concat(pusht ? ["Mean max coverage"] : [], ["Labels = oracle phase", "Labels used"]),
      order.map((n) => {
        const m = s[n];
        const diff = m.success_diff_vs_max;
        return { dataset: { mode: n }, cells: [m.title, pm(dash(m.success_rate) ? null : 100 * m.success_rate, dash(m.success_sd) ? null : 100 * m.success_sd, 1) + "%",
          Math.round(100 * m.success_ci95[0]) + "–" + Math.round(100 * m.success_ci95[1]) + "%",
          n === "max" || dash(diff) ? "–" : fmt.signed(diff, 1)].concat(paired(m.success_vs_max_paired),
          pusht ? [num(m.mean_max_coverage, 3)] : [], [pct(m.oracle_agreement, 0), labelChips(m.label_histogram)]) };
      }), { id: "ro-success-table", "data-testid": "success-table" });
    const nfe = table(["Mode", "Triple", "Horizon", "Actions / call", "Calls / episode", "NFE / call", "NFE / episode", "NFE total", "Fallback rate", "Escalated", "Triples used"], order.map((n) => {
      const m = s[n], t = v.modes[n].triple;
      return { dataset: { mode: n }, cells: [m.title, t ? bareTriple(t) : "by label", horizon(t, dflt), num(m.actions_per_call, 2), num(m.calls_per_episode, 1), num(m.nfe_per_call, 1),
        num(m.nfe_per_episode, 0), pm(m.nfe_total, m.nfe_total_sd, 0), pct(m.fallback_rate), pct(m.escalation_rate), labelChips(m.triple_histogram)] };
    }), { id: "ro-nfe-table", "data-testid": "nfe-table" });
    const fr = v.summary.frontier;
    let frontierCard;
    if (fr) {
      const diffCell = (p) => p ? fmt.signed(p.diff_points, 1) + " (" + fmt.signed(p.ci95_points[0], 1) + " to " + fmt.signed(p.ci95_points[1], 1) + ")" : "–";
      const rows = [...new Set(["max", fr.mode].concat(order.filter((n) => !["max", "min", "fixed", "matched"].includes(s[n].kind))))];
      const vsFront = table(["Mode", "Success", "Diff vs max (paired 95% CI)", "Diff vs frontier (paired 95% CI)", "Actions / call", "NFE / episode",
        "NFE fold vs frontier", "Compute fold vs frontier", "Compute fold vs max"], rows.map((n) => {
        const m = s[n], vf = m.vs_frontier || {}, f = m.fold_vs_max || {};
        return { dataset: { mode: n }, cells: [m.title, pct(m.success_rate, 1), n === "max" ? "–" : diffCell(m.success_vs_max_paired),
          diffCell(vf.paired), num(m.actions_per_call, 2), num(m.nfe_per_episode, 0), fold(vf.nfe_per_episode), fold(vf.compute_s), n === "max" ? "1×" : fold(f.compute_s)] };
      }), { id: "ro-frontier-table", "data-testid": "frontier-table" });
      const cands = table(["Uniform budget", "Success", "Diff vs max (points)", "Actions / call", "NFE / call", "NFE / episode", "Within tolerance"],
        fr.candidates.map((c) => ({ dataset: { mode: c.mode }, cells: [s[c.mode].title, pct(c.success_rate, 1), fmt.signed(c.diff_points, 1),
          num(s[c.mode].actions_per_call, 2), num(c.nfe_per_call, 1), num(c.nfe_per_episode, 0), c.within ? "yes" : "no"] })), { id: "ro-frontier-candidates" });
      frontierCard = card("Against the fixed-budget frontier",
        el("p", { id: "ro-frontier", "data-mode": fr.mode, text: "Frontier: " + s[fr.mode].title + ", the cheapest uniform budget within " + fr.tolerance_points +
          " points of max on the same episodes. Fold = the reference's cost / this mode's (above 1×: this mode is cheaper)." }), vsFront, cands);
    } else {
      frontierCard = card("Against the fixed-budget frontier", el("p", { class: "muted", id: "ro-frontier",
        text: "This run has no max mode (or predates the frontier): start a run with the frontier mode to compare adaptive with the cheapest uniform budget." }));
    }
    box.replaceChildren(
      frontierCard,
      card("Computation time per mode", el("p", { class: "small muted", text: "Compute = policy + classifier + rendering its frames, summed over one inference seed's episodes (the paper's computation time), mean ± sd across inference seeds. Fold = max's total / this mode's." }), time),
      card("Success per mode", succ),
      card("NFE per call and per episode", nfe),
      card("Plots", el("div", { class: "ro-plots", id: "ro-plots" }, v.plots.map((p, i) => el("figure", { dataset: { plot: p.kind } },
        el("img", { src: "/api/rollouts/" + id + "/plots/" + i + ".png", alt: p.title, loading: "lazy" }), el("figcaption", { text: p.title }))))),
      card("Episode videos", v.videos.length ? el("div", { class: "ro-videos", id: "ro-videos" }, v.videos.map((vid, i) => el("figure", { dataset: { mode: vid.mode } },
        el("video", { src: "/api/rollouts/" + id + "/videos/" + i + ".mp4", controls: true, preload: "metadata", muted: true }),
        el("figcaption", { text: vid.title + " · seed " + vid.seed + " · " + (vid.success ? "success" : "failure") + " · NFE " + fmt.int(vid.nfe) + " · labels " + labelChips(vid.labels) }))))
        : el("p", { class: "muted", text: "No videos in this run (start it with videos on)." })),
      card("Seeds, configuration, code version", kv([
        ["code version", v.code_version], ["created", fmt.date(v.created_at)], ["env seeds", v.seeds.env[0] + " … " + v.seeds.env[v.seeds.env.length - 1] + " (" + v.seeds.env.length + ")"],
        ["inference seeds", v.seeds.sample_seeds.join(", ")], ["mapping", mappingTable(v.mapping, dflt, "ro-mapping")], ["max triple", v.max_triple], ["options", v.options],
        ["checkpoint", v.checkpoint], ["classifiers", v.classifiers], ["device / threads / vector", v.device + " / " + v.torch_threads + " / " + v.vector],
        ["wall time", num(v.wall_s, 1) + " s"], ["configuration", v.config]])));
  }

  function renderCalibration(v) {
    const e = v.evidence;
    $("ro-sub").textContent = [v.env, "policy " + v.policy, "artifact " + v.artifact, "tolerance " + e.tolerance, ...(e.min_share ? ["rare-label share " + e.min_share] : []), ...(e.margin_se ? ["margin " + e.margin_se + " SE (floor " + (100 * e.floor).toFixed(1) + "%)"] : []), ...(e.backoff_slack !== undefined ? ["back-off slack " + e.backoff_slack] : []), ...(e.replayed_runs ? [e.replayed_runs + " of " + e.runs + " runs replayed after a requeue"] : []), "code " + e.code_version].join(" · ");
    const b = e.baseline;
    const rows = Object.entries(e.labels).map(([lab, ev]) => ({ dataset: { label: lab }, cells: [lab, ev.base, ev.chosen, fmt.int(ev.observed_calls) + (ev.share != null ? " (" + pct(ev.share) + ")" : ""),
      ev.tried.map((t) => t.triple + " (" + t.n_success + "/" + t.episodes + (t.within_tolerance ? " ✓" : " ✗") + ")").join("; ") || "–", ev.reason] }));
    const backoff = (e.backoff || []).map((s) => ({ dataset: { kept: String(s.kept) }, cells: [String(s.round), s.label + " " + s.from + " → " + s.to,
      s.n_success + "/" + s.episodes, s.passed ? "pass" : "fail", s.kept ? "yes" : "no"] }));
    const written = e.written ? "written as mapping version " + e.written.mapping_version + " of " + e.written.artifact + " (was " + e.written.previous_version + ")" : "dry run: not written";
    $("ro-result").replaceChildren(
      card("New mapping", el("p", { id: "ro-written", text: written }), kv([["mapping", mappingTable(e.mapping, (e.options || {}).action_steps, "ro-mapping")],
        ["base mapping", mappingTable(e.base_mapping, (e.options || {}).action_steps, "ro-base-mapping")], ["max triple", e.max_triple]])),
      card("Evidence per label", el("p", { class: "small muted", text: "All labels at max on the validation seeds: " + b.n_success + "/" + b.episodes + " successes (" + pct(b.success_rate) + "). Each candidate ran with the other labels at max; the first within the tolerance was chosen (✓ within, ✗ not)." }),
        table(["Label", "Base", "Chosen", "Calls at max", "Tried (successes / episodes)", "Why"], rows, { id: "ro-evidence" })),
      card("Whole new mapping", e.combined ? el("p", { text: "success " + pct(e.combined.success_rate) + " (" + e.combined.n_success + "/" + e.combined.episodes + "), NFE per call " + num(e.combined.nfe_per_call, 1) }) : el("p", { class: "muted", text: "not verified" })),
      card("One triple for every label", ...(e.flat ? [el("p", { id: "ro-flat", "data-won": String(e.flat.won), class: e.flat.won ? "warn" : null,
        text: (e.flat.triple ? "Cheapest flat mapping that passes: every label → " + e.flat.triple + ", " + num(e.flat.cost_nfe_per_episode, 0) + " NFE per episode against the calibrated mapping's " + num(e.flat.mapping_cost_nfe_per_episode, 0) + ". " : "") + e.flat.note }),
        table(["Every label at", "Successes", "Verdict"], e.flat.tried.map((t) => ({ cells: [t.triple, t.n_success + "/" + t.episodes, t.passed ? "pass" : "fail"] })), { id: "ro-flat-tried" })]
        : [el("p", { class: "muted", id: "ro-flat", text: "not tried (the calibration ran without the flat candidate or without the whole-mapping check)" })])),
      card("Back-off", ...(backoff.length ? [el("p", { class: "small muted", text: "The whole mapping was below the floor: each round tried every label's next rung, least added compute first, and kept the first that passed, else the one that won back the most successes." }),
        table(["Round", "Step", "Successes", "Verdict", "Kept"], backoff, { id: "ro-backoff" })]
        : [el("p", { class: "muted", id: "ro-backoff-none", text: e.combined ? "not needed: the whole mapping passed" : "not verified" })])),
      card("Seeds and configuration", kv([["validation seeds", e.seeds.validation[0] + " … " + e.seeds.validation[e.seeds.validation.length - 1]],
        ["test seeds avoided", e.seeds.test_avoided.join(" … ") || "–"], ["inference seeds", e.seeds.sample_seeds.join(", ")], ["grid", e.grid.join(", ")],
        ["options", e.options], ["runs", String(e.runs)], ["wall time", num(e.wall_s, 1) + " s"]])));
  }

  function clock(seconds) {
    const s = Math.max(0, Math.round(seconds));
    const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), r = s % 60;
    return (h ? h + ":" + String(m).padStart(2, "0") : String(m)) + ":" + String(r).padStart(2, "0");
  }

  function detailPage() {
    const id = page.job_id;
    let timer = null;
    // while the job runs: what it does now (a phase from its first second), elapsed time, a rough time left
    // from the progress so far, and Cancel
    function showProgress(j) {
      const st = $("ro-status");
      st.className = "badge " + (BADGE[j.status] || "");
      st.textContent = j.status;
      st.dataset.status = j.status;
      const p = j.progress || 0;
      const waiting = j.status === "queued";
      $("ro-message").textContent = waiting ? "queued: waiting for a worker to pick the job up" : (j.message || j.status);
      $("ro-percent").textContent = fmt.pct(p, 1);
      $("ro-bar").style.width = (j.finished ? 100 * p : Math.max(2, 100 * p)).toFixed(1) + "%";
      $("ro-bar").dataset.progress = String(p);
      $("ro-bar-box").classList.toggle("working", !j.finished);
      const since = Date.parse(waiting ? j.created_at : (j.started_at || j.created_at));
      const elapsed = (Date.now() - since) / 1000;
      let meta = "";
      if (!j.finished && !Number.isNaN(since)) {
        meta = (waiting ? "queued for " : "running for ") + clock(elapsed);
        if (!waiting && p >= 0.05 && p < 1) meta += " · about " + clock(elapsed * (1 - p) / p) + " left at this pace";
      } else if (j.finished && j.started_at && j.finished_at) {
        meta = j.status + " after " + clock((Date.parse(j.finished_at) - Date.parse(j.started_at)) / 1000);
      }
      $("ro-elapsed").textContent = meta;
      const cancel = $("ro-cancel");
      cancel.hidden = j.finished;
      if (j.cancel_requested && !j.finished) { cancel.disabled = true; cancel.textContent = "Cancelling…"; }
    }
    $("ro-cancel").addEventListener("click", async () => {
      const btn = $("ro-cancel");
      if (btn.disabled) return;
      btn.disabled = true;
      btn.textContent = "Cancelling…";
      try {
        const j = await api("POST", "/api/jobs/" + id + "/cancel");
        toast(j.status === "cancelled" ? "Job " + id + " cancelled." : "Cancel requested: job " + id + " stops within seconds.", "ok");
        clearTimeout(timer);
        poll();
      } catch (err) {
        showError("ro-error", err.message);
        btn.disabled = false;
        btn.textContent = "Cancel";
      }
    });
    async function poll() {
      let j;
      try { j = await api("GET", "/api/jobs/" + id + "?log_after=0&log_limit=1"); } catch (err) {
        if (err.status !== 401) showError("ro-error", err.message);
        timer = setTimeout(poll, 4000);
        return;
      }
      showProgress(j);
      if (j.status === "failed") showError("ro-error", "Failed: " + (j.error || ""));
      if (!j.finished) { timer = setTimeout(poll, 1000); return; }
      if (j.status !== "succeeded") {
        if (j.status === "cancelled") $("ro-message").textContent = "cancelled: no results were kept";
        $("rollout-app").dataset.state = j.status;
        return;
      }
      let v;
      try { v = await api("GET", "/api/rollouts/" + id); } catch (err) { showError("ro-error", err.message); return; }
      $("ro-progress").hidden = true;
      $("ro-downloads").replaceChildren(...v.downloads.map((name) => el("a", { class: "btn small", href: "/api/rollouts/" + id + "/files/" + name, text: name, dataset: { download: name } })));
      if (v.kind === "calibrate") renderCalibration(v); else renderRollout(v, id);
      $("ro-result").hidden = false;
      $("rollout-app").dataset.state = "ready";
    }
    poll();
  }

  if ($("rollouts-app")) listPage();
  if ($("rollout-app")) detailPage();
})();
