/* The projects list (also the project picker of /review and /agreement). */
(function () {
  "use strict";
  const { api, el, fmt, labelColor } = DASIP;
  const page = DASIP.pageData();
  const me = page.me || {};
  const box = document.getElementById("project-list");

  // counts: the project's frames by consensus status; a frame is complete once it has its k votes.
  function progressOf(p) {
    const c = p.counts;  // ProjectCounts (app/schemas/projects.py)
    return { total: c.frames, complete: c.resolved + c.review, review: c.review, episodes: c.episodes };
  }

  function card(p) {
    const enc = encodeURIComponent(p.name);
    const pr = progressOf(p);
    const mine = { done_today: null, remaining: null };
    const share = pr.total ? pr.complete / pr.total : 0;
    const target = page.target === "review" ? "/projects/" + enc + "/review"
      : page.target === "agreement" ? "/projects/" + enc + "/agreement" : "/projects/" + enc;
    const legend = el("div", { class: "label-legend" }, (p.labels || []).map((l, i) =>
      el("span", { title: l.description || "" }, el("span", { class: "chip", style: { "--chip": labelColor(i) }, text: l.letter }), l.name || "")));
    const actions = el("div", { class: "actions" },
      el("a", { class: "btn primary", href: "/projects/" + enc + "/label", text: "Label" }),
      el("a", { class: "btn", href: "/projects/" + enc + "/timeline", text: "Timeline mode" }),
      el("a", { class: "btn", href: "/projects/" + enc, text: "Overview" }),
      me.is_researcher ? el("a", { class: "btn", href: "/projects/" + enc + "/agreement", text: "Agreement" }) : null,
      me.is_researcher ? el("a", { class: "btn", href: "/projects/" + enc + "/review", text: "Review" + (pr.review ? " (" + pr.review + ")" : "") }) : null);
    return el("article", { class: "card project-card", "data-project": p.name },
      el("h2", {}, el("a", { href: target, text: p.title || p.name })),
      el("div", { class: "meta", text: [p.title && p.title !== p.name ? p.name : null,
        fmt.int(pr.episodes) + " episodes", fmt.int(pr.total) + " frames", "k = " + p.k].filter(Boolean).join(" · ") }),
      p.description ? el("p", { class: "small muted", text: p.description }) : null,
      el("div", { class: "row", style: { justifyContent: "space-between", marginBottom: "4px" } },
        el("span", { class: "small muted", text: "frames with all " + p.k + " votes" }),
        el("span", { class: "small", text: fmt.int(pr.complete) + " / " + fmt.int(pr.total) + " (" + fmt.pct(share) + ")" })),
      el("div", { class: "bar ok" }, el("i", { style: { width: (100 * share).toFixed(1) + "%" } })),
      el("div", { class: "row small", style: { marginTop: "10px", gap: "18px" } },
        el("span", {}, el("strong", { class: "mine-today", text: fmt.int(mine.done_today) }), " done by you today"),
        el("span", {}, el("strong", { class: "mine-remaining", text: fmt.int(mine.remaining) }), " remaining for you"),
        pr.review ? el("span", {}, el("strong", { text: fmt.int(pr.review) }), " in review") : null),
      el("div", { style: { marginTop: "12px" } }, legend),
      actions);
  }

  async function load() {
    try {
      const raw = await api("GET", "/api/projects");
      const list = raw;
      box.replaceChildren();
      if (!list.length) {
        box.appendChild(el("div", { class: "card empty" },
          el("p", { text: "No projects yet." }),
          me.is_researcher ? el("a", { class: "btn primary", href: "/import", text: "Import episodes to start one" })
            : el("p", { class: "small", text: "A researcher creates projects by importing episodes." })));
        return;
      }
      list.forEach((p) => {
        const c = card(p);
        box.appendChild(c);
        // The list has no per-user numbers: ask for each project's progress (a handful of projects at most).
        api("GET", "/api/projects/" + encodeURIComponent(p.name) + "/progress").then((m) => {
          c.querySelector(".mine-today").textContent = fmt.int(m.done_today);
          c.querySelector(".mine-remaining").textContent = fmt.int(m.remaining);
        }).catch(() => {});
      });
    } catch (err) {
      if (err.status === 401) return;
      box.replaceChildren(el("div", { class: "alert error", text: "Cannot load the projects: " + err.message }));
    }
  }
  load();
})();
