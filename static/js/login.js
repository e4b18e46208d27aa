/* Login: JSON login, then go where the user was going (only a path on this site). */
(function () {
  "use strict";
  const form = document.getElementById("login-form");
  const errorBox = document.getElementById("login-error");
  const data = DASIP.pageData();

  // "//evil.example" and "/\evil" are protocol-relative in browsers: accept only plain local paths.
  function safeNext(raw) {
    if (!raw || typeof raw !== "string") return "/projects";
    if (!raw.startsWith("/") || raw.startsWith("//") || raw.startsWith("/\\") || raw.startsWith("/login")) return "/projects";
    return raw;
  }

  function showError(text) {
    errorBox.textContent = text;
    errorBox.hidden = false;
  }

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const username = form.username.value.trim();
    const password = form.password.value;
    if (!username || !password) { showError("Enter your user name and password."); return; }
    const button = form.querySelector("button[type=submit]");
    button.disabled = true;
    errorBox.hidden = true;
    try {
      const res = await DASIP.api("POST", "/api/auth/login", { username, password }, { noRedirect: true });
      if (res && res.csrf_token) DASIP.setCsrfToken(res.csrf_token);
      window.location.assign(safeNext(data.next));
    } catch (err) {
      if (err.status === 401 || err.status === 400 || err.status === 403) showError(err.message || "Wrong user name or password.");
      else if (err.status === 429) showError("Too many failed attempts: wait a few minutes, then try again.");
      else showError(err.message);
      button.disabled = false;
      form.password.select();
    }
  });
})();
