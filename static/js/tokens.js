/* Personal API tokens: create (the secret is shown once), list, revoke. Admins see everyone's tokens. */
(function () {
  "use strict";
  const { api, el, fmt, toast } = DASIP;
  const me = DASIP.pageData().me || {};
  const $ = (id) => document.getElementById(id);
  let owners = {};

  async function load() {
    const body = $("tokens-table").querySelector("tbody");
    const cols = me.is_admin ? 7 : 6;
    try {
      const list = await api("GET", "/api/tokens");
      if (me.is_admin && !Object.keys(owners).length) {
        try { (await api("GET", "/api/users")).forEach((u) => { owners[u.id] = u.name; }); } catch (e) { owners = {}; }
      }
      body.replaceChildren();
      const mine = list.filter((t) => !t.revoked && t.user_id === me.id).length;
      $("active-tokens").textContent = mine === 1 ? "1 active token; scripts using it" : mine + " active tokens; scripts using them";
      if (!list.length) { body.appendChild(el("tr", {}, el("td", { colspan: cols, class: "empty", text: "No tokens yet." }))); return; }
      list.forEach((t) => body.appendChild(el("tr", { "data-token": t.id },
        el("td", { text: t.name || "token" }),
        el("td", { class: "mono", text: (t.prefix || "") + "…" }),
        me.is_admin ? el("td", { text: owners[t.user_id] || String(t.user_id) }) : null,
        el("td", { class: "small", text: fmt.date(t.created_at) }),
        el("td", { class: "small", text: t.last_used_at ? fmt.date(t.last_used_at) : "never" }),
        el("td", {}, t.revoked ? el("span", { class: "badge bad", text: "revoked" }) : el("span", { class: "badge ok", text: "active" })),
        el("td", { class: "right" }, t.revoked ? null : el("button", { type: "button", class: "btn small danger", text: "Revoke", onclick: () => revoke(t) })))));
    } catch (err) {
      if (err.status !== 401) body.replaceChildren(el("tr", {}, el("td", { colspan: cols, class: "alert error", text: err.message })));
    }
  }

  async function revoke(t) {
    if (!window.confirm("Revoke the token “" + (t.name || t.prefix) + "”? Scripts using it stop working at once.")) return;
    try {
      await api("DELETE", "/api/tokens/" + encodeURIComponent(t.id));
      toast("Token revoked.", "ok");
    } catch (err) {
      if (err.status !== 401) toast(err.message, "error");
    }
    load();
  }

  $("token-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    $("token-error").hidden = true;
    try {
      const t = await api("POST", "/api/tokens", { name: $("token-name").value.trim() || "token" });
      $("token-value").textContent = t.token;
      $("token-shown").hidden = false;
      $("token-name").value = "";
      load();
    } catch (err) {
      if (err.status === 401) return;
      $("token-error").textContent = err.message;
      $("token-error").hidden = false;
    }
  });
  $("token-copy").addEventListener("click", async () => {
    try { await navigator.clipboard.writeText($("token-value").textContent); toast("Copied.", "ok", 1200); }
    catch (e) {
      const range = document.createRange();
      range.selectNodeContents($("token-value"));
      const sel = window.getSelection(); sel.removeAllRanges(); sel.addRange(range);
      toast("Selected: press Ctrl+C to copy.", "info");
    }
  });
  $("password-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const box = $("password-error");
    box.hidden = true;
    try {
      const res = await api("POST", "/api/auth/password", {
        old_password: $("old-password").value, new_password: $("new-password").value,
        revoke_tokens: $("revoke-tokens").checked,
      });
      if (res && res.csrf_token) DASIP.setCsrfToken(res.csrf_token); // the new session has a new CSRF token
      $("password-form").reset();
      let said = "Password changed; your other sessions have ended.";
      if (res && res.tokens_revoked) said += " " + res.tokens_revoked + " API token(s) revoked.";
      else if (res && res.tokens_active) said += " Your " + res.tokens_active + " API token(s) still work.";
      toast(said, "ok");
      load();
    } catch (err) {
      if (err.status === 401) return;
      box.textContent = err.message;
      box.hidden = false;
    }
  });
  load();
})();
