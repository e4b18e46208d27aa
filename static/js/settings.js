/* Project settings (admins): k, the consensus rule, who may label, the label set with descriptions and example
 * frames, guidelines (markdown, previewed as DOM, never HTML), task presets. One PATCH saves everything; the
 * API's message is shown when it refuses a value (a letter change after votes, k above the annotators, HTML). */
(function () {
  "use strict";
  const { api, el, toast } = DASIP;
  const page = DASIP.pageData();
  const P = encodeURIComponent(page.project);
  const $ = (id) => document.getElementById(id);
  const app = $("settings-app");

  const state = { project: null, labels: [], users: [], presets: [], episodes: [], locked: false };

  function copyLabels(labels) {
    return (labels || []).map((l) => ({ letter: l.letter, name: l.name || "", description: l.description || "",
      examples: (l.examples || []).slice() }));
  }

  function renderLabels() {
    const body = $("s-labels").querySelector("tbody");
    body.replaceChildren();
    state.labels.forEach((l, i) => {
      const letter = el("input", { type: "text", class: "s-letter", maxlength: "1", value: l.letter, disabled: state.locked,
        "aria-label": "letter " + (i + 1), style: { width: "48px", textTransform: "uppercase" } });
      letter.addEventListener("input", () => { l.letter = letter.value.toUpperCase(); renderExampleLabels(); });
      const name = el("input", { type: "text", class: "s-name", maxlength: "64", value: l.name, "aria-label": "name of " + l.letter });
      name.addEventListener("input", () => { l.name = name.value; });
      const desc = el("textarea", { class: "s-desc", maxlength: "2000", "aria-label": "description of " + l.letter });
      desc.value = l.description;
      desc.addEventListener("input", () => { l.description = desc.value; });
      const ex = el("div", { class: "examples" }, l.examples.map((fid) => el("div", { class: "ex", "data-frame": fid },
        el("img", { src: "/api/frames/" + encodeURIComponent(fid) + "/image", alt: "example " + fid }),
        el("button", { type: "button", class: "btn small", title: "remove", text: "×",
          onclick: () => { l.examples = l.examples.filter((x) => x !== fid); renderLabels(); } }))));
      const remove = el("button", { type: "button", class: "btn small ghost", text: "remove", disabled: state.locked,
        onclick: () => { state.labels.splice(i, 1); renderLabels(); renderExampleLabels(); } });
      body.appendChild(el("tr", { "data-letter": l.letter }, el("td", {}, letter), el("td", {}, name), el("td", {}, desc),
        el("td", {}, ex.childNodes.length ? ex : el("span", { class: "small muted", text: "none" })), el("td", {}, remove)));
    });
    $("s-add-label").disabled = state.locked;
  }

  function renderExampleLabels() {
    const select = $("s-ex-label");
    const keep = select.value;
    select.replaceChildren(...state.labels.map((l) => el("option", { value: l.letter, text: l.letter + " · " + (l.name || l.letter) })));
    if (keep && state.labels.some((l) => l.letter === keep)) select.value = keep;
  }

  async function showEpisodeFrames() {
    const strip = $("s-ex-frames");
    strip.replaceChildren();
    const id = $("s-ex-episode").value;
    if (!id) return;
    try {
      const ep = await api("GET", "/api/episodes/" + encodeURIComponent(id));
      (ep.frames || []).forEach((f) => strip.appendChild(el("button", {
        type: "button", class: "thumb", "data-frame": f.id, title: "step " + f.index,
        onclick: () => addExample(f.id),
      }, el("img", { src: f.image_url, alt: "" }), el("span", { class: "idx", text: String(f.index) }))));
    } catch (err) {
      if (err.status !== 401) strip.appendChild(el("span", { class: "muted", text: "Frames unavailable: " + err.message }));
    }
  }

  function addExample(frameId) {
    const l = state.labels.find((x) => x.letter === $("s-ex-label").value);
    if (!l) return;
    if (l.examples.includes(frameId)) { toast("Frame " + frameId + " is an example of " + l.letter + " already.", "info"); return; }
    if (l.examples.length >= 8) { toast("At most 8 examples a label.", "warn"); return; }
    l.examples.push(frameId);
    renderLabels();
  }

  function renderUsers(allowed) {
    const box = $("s-users");
    box.replaceChildren();
    state.users.filter((u) => u.is_active).forEach((u) => box.appendChild(el("label", { class: "chip-check", "data-user": u.name },
      el("input", { type: "checkbox", value: u.name, checked: allowed ? allowed.includes(u.name) : false }),
      " " + u.name + " ", el("span", { class: "badge" + (u.simulated ? " sim" : ""), text: u.simulated ? "simulated" : u.role }))));
    syncWho();
  }

  function syncWho() {
    const list = $("s-who-list").checked;
    $("s-users").querySelectorAll("input").forEach((i) => { i.disabled = !list; });
    const n = $("s-users").querySelectorAll("input:checked").length;
    $("s-who-note").textContent = list ? n + " account" + (n === 1 ? "" : "s") + " may label; k may not be higher."
      : "Every account may label; the project's annotators are the annotator accounts and whoever else has voted here.";
  }

  function syncRule() {
    const plurality = $("s-rule").value === "plurality";
    $("s-share-field").hidden = !plurality;
    const share = Number($("s-share").value || 0);
    $("s-rule-text").textContent = plurality
      ? "The label with the most votes wins" + (share > 0 ? " if it has at least " + share + "% of them" : "") + "; otherwise the frame goes to review."
      : "The label wins only with more than half of the frame's votes; otherwise the frame goes to review.";
  }

  function renderPreview() {
    $("s-preview").replaceChildren(DASIP.markdown($("s-guidelines").value));
  }

  function fill(p) {
    state.project = p;
    state.labels = copyLabels(p.labels);
    state.locked = ((p.counts || {}).votes || 0) > 0;
    $("s-title").value = p.title || "";
    $("s-description").value = p.description || "";
    $("s-k").value = String(p.k);
    $("s-rule").value = (p.consensus || {}).rule || "majority";
    $("s-share").value = String(Math.round(100 * ((p.consensus || {}).min_share || 0)));
    $("s-guidelines").value = p.guidelines || "";
    $("s-who-everyone").checked = p.labellers === null || p.labellers === undefined;
    $("s-who-list").checked = !$("s-who-everyone").checked;
    $("s-letters-note").textContent = state.locked
      ? "The project has votes: its letters are fixed. Names, descriptions and examples can still change."
      : "No votes yet: letters can still change (one upper-case letter or digit each).";
    renderLabels();
    renderExampleLabels();
    renderUsers(p.labellers);
    syncRule();
    renderPreview();
  }

  function body() {
    const rule = $("s-rule").value;
    const out = {
      title: $("s-title").value,
      description: $("s-description").value,
      k: Number($("s-k").value),
      consensus: { rule: rule, min_share: rule === "plurality" ? Number($("s-share").value || 0) / 100 : 0 },
      guidelines: $("s-guidelines").value,
      labels: state.labels.map((l) => ({ letter: l.letter, name: l.name, description: l.description, examples: l.examples })),
    };
    out.labellers = $("s-who-list").checked
      ? [...$("s-users").querySelectorAll("input:checked")].map((i) => i.value) : null;
    return out;
  }

  async function save(ev) {
    ev.preventDefault();
    $("s-error").hidden = true;
    $("s-saved").hidden = true;
    $("s-save").disabled = true;
    try {
      await api("PATCH", "/api/projects/" + P, body());
      fill(await api("GET", "/api/projects/" + P));
      $("s-saved").hidden = false;
      toast("Settings saved.", "ok");
    } catch (err) {
      if (err.status === 401) return;
      $("s-error").textContent = "Not saved: " + err.message;
      $("s-error").hidden = false;
      $("s-error").scrollIntoView({ block: "nearest" });
    } finally {
      $("s-save").disabled = false;
    }
  }

  function applyPreset() {
    const preset = state.presets.find((x) => x.name === $("s-preset").value);
    if (!preset) return;
    const letters = state.labels.map((l) => l.letter).join("");
    const theirs = preset.labels.map((l) => l.letter).join("");
    if (state.locked && letters !== theirs) {
      toast("The project has votes, so its letters (" + letters + ") cannot become " + theirs + ".", "error");
      return;
    }
    const examples = Object.fromEntries(state.labels.map((l) => [l.letter, l.examples]));
    state.labels = preset.labels.map((l) => ({ letter: l.letter, name: l.name, description: l.description, examples: examples[l.letter] || [] }));
    $("s-guidelines").value = preset.guidelines || "";
    renderLabels();
    renderExampleLabels();
    renderPreview();
    toast("Preset “" + preset.title + "” applied to the form: save to keep it.", "info");
  }

  $("settings-form").addEventListener("submit", save);
  $("s-rule").addEventListener("change", syncRule);
  $("s-share").addEventListener("input", syncRule);
  $("s-guidelines").addEventListener("input", renderPreview);
  $("s-who-everyone").addEventListener("change", syncWho);
  $("s-who-list").addEventListener("change", syncWho);
  $("s-users").addEventListener("change", syncWho);
  $("s-ex-episode").addEventListener("change", showEpisodeFrames);
  $("s-apply-preset").addEventListener("click", applyPreset);
  $("s-add-label").addEventListener("click", () => {
    state.labels.push({ letter: "", name: "", description: "", examples: [] });
    renderLabels();
  });

  async function start() {
    try {
      const [p, users, presets, episodes] = await Promise.all([
        api("GET", "/api/projects/" + P), api("GET", "/api/users"), api("GET", "/api/label-presets"),
        api("GET", "/api/projects/" + P + "/episodes"),
      ]);
      state.users = users || [];
      state.presets = presets || [];
      state.episodes = episodes || [];
      $("s-preset").replaceChildren(...state.presets.map((x) => el("option", { value: x.name, text: x.title })));
      $("s-ex-episode").replaceChildren(...state.episodes.map((e) => el("option", { value: e.id, text: e.name })));
      fill(p);
      await showEpisodeFrames();
      app.dataset.state = "ready";
    } catch (err) {
      if (err.status === 401) return;
      $("s-error").textContent = "Cannot load the settings: " + err.message;
      $("s-error").hidden = false;
    }
  }
  start();
})();
