/* The import page: choose or name a project, drop files, upload them with progress; the API's error is shown
 * as it comes (bad uploads store nothing). A new project name is sent with create=true: the import creates the
 * project (the paper's label set, k = 3) in its own transaction, so researchers can start a project here.
 * "In the background" (chosen for files over BACKGROUND_FROM) sends background=true: the server checks the
 * upload, answers with an import job, and the page follows the job until it ends. */
(function () {
  "use strict";
  const { api, upload, el, fmt, toast } = DASIP;
  const page = DASIP.pageData();
  const $ = (id) => document.getElementById(id);
  const NEW = "__new__";
  const NAME_RE = /^[a-z0-9][a-z0-9_-]{0,63}$/; // app.services.projects.PROJECT_NAME_RE
  const BACKGROUND_FROM = 100 * 1024 * 1024; // bytes: a file this large is imported by a job
  const POLL_MS = 1000;
  let files = [];
  let backgroundTouched = false; // once the researcher sets the box, the page stops choosing for them

  function size(n) {
    if (n < 1024) return n + " B";
    if (n < 1024 * 1024) return (n / 1024).toFixed(1) + " KB";
    if (n < 1024 * 1024 * 1024) return (n / 1024 / 1024).toFixed(1) + " MB";
    return (n / 1024 / 1024 / 1024).toFixed(2) + " GB";
  }

  function renderFiles() {
    const box = $("file-list");
    box.replaceChildren();
    files.forEach((f, i) => box.appendChild(el("div", { class: "file" },
      el("span", { text: f.name }),
      el("span", { class: "row" }, el("span", { class: "muted small", text: size(f.size) }),
        el("button", { type: "button", class: "btn small ghost", text: "remove", onclick: () => { files.splice(i, 1); renderFiles(); } })))));
    $("import-submit").disabled = files.length === 0;
    if (!backgroundTouched) $("background").checked = files.some((f) => f.size >= BACKGROUND_FROM);
  }

  function addFiles(list) {
    for (const f of list) if (!files.some((g) => g.name === f.name && g.size === f.size)) files.push(f);
    renderFiles();
    $("import-error").hidden = true;
  }

  const zone = $("dropzone");
  const input = $("file-input");
  zone.addEventListener("click", () => input.click());
  zone.addEventListener("keydown", (ev) => { if (ev.key === "Enter" || ev.key === " ") { ev.preventDefault(); input.click(); } });
  input.addEventListener("change", () => { addFiles(input.files); input.value = ""; });
  ["dragenter", "dragover"].forEach((t) => zone.addEventListener(t, (ev) => { ev.preventDefault(); zone.classList.add("over"); }));
  ["dragleave", "drop"].forEach((t) => zone.addEventListener(t, (ev) => { ev.preventDefault(); zone.classList.remove("over"); }));
  zone.addEventListener("drop", (ev) => {
    const items = ev.dataTransfer ? ev.dataTransfer.items : null;
    if (items && [...items].some((it) => it.webkitGetAsEntry && it.webkitGetAsEntry() && it.webkitGetAsEntry().isDirectory)) {
      toast("Folders cannot be uploaded as they are: zip the folder first (a zarr or LeRobot dataset is a folder).", "warn", 6000);
    }
    if (ev.dataTransfer && ev.dataTransfer.files.length) addFiles([...ev.dataTransfer.files].filter((f) => f.size > 0 || f.type));
  });
  // A file dropped next to the zone must not make the browser leave the page.
  window.addEventListener("dragover", (ev) => ev.preventDefault());
  window.addEventListener("drop", (ev) => ev.preventDefault());

  $("background").addEventListener("change", () => { backgroundTouched = true; });

  // Follow an import job until it ends: its progress on the bar, its message in the status line.
  async function followJob(started, name) {
    const id = started.job.id;
    const status = $("import-status");
    const bar = $("upload-bar");
    for (;;) {
      const j = await api("GET", "/api/jobs/" + id + "?log_limit=1");
      bar.firstElementChild.style.width = (100 * (j.progress || 0)).toFixed(0) + "%";
      status.replaceChildren("Job ", el("a", { href: started.url, text: "#" + id }), " (" + j.status + "): " + (j.message || name));
      if (j.finished) {
        if (j.status === "succeeded") return { ...j.result, job: id };
        const err = new Error("job #" + id + " " + j.status + (j.error ? ": " + j.error : ""));
        err.status = 422;
        throw err;
      }
      await new Promise((r) => setTimeout(r, POLL_MS));
    }
  }

  const select = $("project-select");
  select.addEventListener("change", () => { $("new-name-field").hidden = select.value !== NEW; });

  async function loadProjects() {
    let list = [];
    try {
      const raw = await api("GET", "/api/projects");
      list = raw;
    } catch (err) {
      if (err.status === 401) return;
    }
    select.replaceChildren();
    list.forEach((p) => select.appendChild(el("option", { value: p.name, text: p.title && p.title !== p.name ? p.title + " (" + p.name + ")" : p.name, selected: p.name === page.chosen })));
    select.appendChild(el("option", { value: NEW, text: "+ a new project…", selected: !list.length }));
    $("new-name-field").hidden = select.value !== NEW;
  }

  function showError(text) {
    $("import-error").textContent = text;
    $("import-error").hidden = false;
  }

  $("import-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const project = select.value === NEW ? $("new-name").value.trim() : select.value;
    if (!NAME_RE.test(project)) { showError("Project name: use 1–64 lower-case letters, digits, “-” or “_”, starting with a letter or digit."); return; }
    const every = Number($("every").value);
    if (!Number.isInteger(every) || every < 1) { showError("Every n-th step: a whole number of at least 1."); return; }
    if (!files.length) { showError("Choose at least one file."); return; }
    $("import-error").hidden = true;
    $("import-submit").disabled = true;
    const bar = $("upload-bar");
    const isNew = select.value === NEW;
    const results = [];
    try {
      // One request per file: each import is all-or-nothing on the server.
      for (const [i, f] of files.entries()) {
        const form = new FormData();
        form.append("file", f, f.name);
        form.append("every", String(every));
        form.append("adaptive", $("adaptive").checked ? "true" : "false");
        // A new name: the server creates the project inside the import's transaction (a bad file leaves none).
        if (isNew) form.append("create", "true");
        const background = $("background").checked;
        if (background) form.append("background", "true");
        bar.hidden = false;
        $("import-status").textContent = "Uploading " + f.name + (files.length > 1 ? " (" + (i + 1) + " of " + files.length + ")" : "") + "…";
        let res = await upload("/api/projects/" + encodeURIComponent(project) + "/imports", form, (share) => {
          bar.firstElementChild.style.width = (100 * share).toFixed(0) + "%";
          if (share >= 1) $("import-status").textContent = background ? "Checking " + f.name + "…" : "Reading " + f.name + " and extracting frames…";
        });
        if (background) res = await followJob(res, f.name);
        results.push({ file: f, res: res });
      }
      $("import-status").textContent = "";
      const body = $("import-result-body");
      body.replaceChildren(
        el("p", {}, "Project ", el("strong", { text: project }), ":"),
        el("table", { class: "table small" }, el("tbody", {}, results.map((r) => el("tr", {},
          el("td", {}, r.file.name, r.res.job ? el("a", { class: "muted small", href: "/jobs/" + r.res.job, text: " (job #" + r.res.job + ")" }) : ""),
          el("td", { text: r.res.source_format || "" }),
          el("td", { class: "num", text: fmt.int(r.res.episodes) + " episodes" }),
          el("td", { class: "num", text: fmt.int(r.res.frames) + " frames" }))))),
        el("div", { class: "row", style: { marginTop: "10px" } },
          el("a", { class: "btn primary", href: "/projects/" + encodeURIComponent(project) + "/label", text: "Start labelling" }),
          el("a", { class: "btn", href: "/projects/" + encodeURIComponent(project), text: "Project overview" })));
      $("import-result").hidden = false;
      files = [];
      renderFiles();
      toast("Import finished.", "ok");
      loadProjects().then(() => { select.value = project; $("new-name-field").hidden = true; });
    } catch (err) {
      $("import-status").textContent = "";
      const done = results.map((r) => r.file.name);
      if (err.status !== 401) {
        showError((done.length ? "Imported " + done.join(", ") + "; then stopped. " : "") +
          "Not imported (nothing of this file was stored): " + err.message);
      }
      files = files.filter((f) => !done.includes(f.name));
      renderFiles();
    } finally {
      bar.hidden = true;
      bar.firstElementChild.style.width = "0%";
    }
  });

  loadProjects();
})();
