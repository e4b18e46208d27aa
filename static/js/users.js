/* Users (admins): add, change a role, set a new password (ends that user's sessions), deactivate. */
(function () {
  "use strict";
  const { api, el, fmt, toast } = DASIP;
  const me = DASIP.pageData().me || {};
  const $ = (id) => document.getElementById(id);
  const ROLES = ["annotator", "researcher", "admin"];

  function randomPassword() {
    const bytes = new Uint8Array(12);
    crypto.getRandomValues(bytes);
    const alphabet = "abcdefghijkmnpqrstuvwxyzABCDEFGHJKLMNPQRSTUVWXYZ23456789";
    return [...bytes].map((b) => alphabet[b % alphabet.length]).join("");
  }

  async function patch(user, body, done) {
    try {
      await api("PATCH", "/api/users/" + encodeURIComponent(user.id), body);
      toast(done, "ok");
      load();
    } catch (err) {
      if (err.status !== 401) toast(user.name + ": " + err.message, "error");
      load();
    }
  }

  function row(u) {
    const roleSelect = el("select", { "aria-label": "role of " + u.name, disabled: u.simulated, style: { width: "140px" } },
      ROLES.map((r) => el("option", { value: r, text: r, selected: r === u.role })));
    roleSelect.addEventListener("change", () => patch(u, { role: roleSelect.value }, u.name + " is now " + roleSelect.value + "."));
    const status = u.simulated ? el("span", { class: "badge sim", text: "simulated" })
      : u.is_active ? el("span", { class: "badge ok", text: "active" }) : el("span", { class: "badge bad", text: "deactivated" });
    const actions = el("div", { class: "row", style: { justifyContent: "flex-end" } });
    if (!u.simulated) {
      actions.appendChild(el("button", { type: "button", class: "btn small", text: "Reset password", onclick: () => {
        const pw = window.prompt("New password for " + u.name + " (at least 8 characters). Their sessions end.", randomPassword());
        if (pw) patch(u, { password: pw }, "Password of " + u.name + " changed: tell them the new one.");
      } }));
      if (u.id !== me.id) {
        actions.appendChild(u.is_active
          ? el("button", { type: "button", class: "btn small danger", text: "Deactivate", onclick: () => {
            if (window.confirm("Deactivate " + u.name + "? They are logged out and cannot log in; their votes stay.")) patch(u, { is_active: false }, u.name + " deactivated.");
          } })
          : el("button", { type: "button", class: "btn small", text: "Activate", onclick: () => patch(u, { is_active: true }, u.name + " can log in again.") }));
      }
    }
    return el("tr", { "data-user": u.name },
      el("td", {}, el("strong", { text: u.name }), u.id === me.id ? el("span", { class: "small muted", text: " (you)" }) : null),
      el("td", {}, roleSelect), el("td", {}, status), el("td", { class: "small muted", text: fmt.date(u.created_at) }),
      el("td", {}, actions));
  }

  async function load() {
    const body = $("users-table").querySelector("tbody");
    try {
      const list = await api("GET", "/api/users");
      body.replaceChildren(...list.map(row));
    } catch (err) {
      if (err.status !== 401) body.replaceChildren(el("tr", {}, el("td", { colspan: 5, class: "alert error", text: err.message })));
    }
  }

  $("gen-password").addEventListener("click", () => { $("new-password").value = randomPassword(); });
  $("add-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const name = $("new-name").value.trim();
    const password = $("new-password").value;
    const box = $("add-error");
    box.hidden = true;
    try {
      await api("POST", "/api/users", { name: name, role: $("new-role").value, password: password });
      toast("Added " + name + ".", "ok");
      $("add-form").reset();
      load();
    } catch (err) {
      if (err.status === 401) return;
      box.textContent = err.message;
      box.hidden = false;
    }
  });
  load();
})();
