/* DASIP studio: the shared helper every page script uses (docs/ui.md, "JS helper").
 *
 *   DASIP.api(method, path, body?, options?) -> Promise<json | null>
 *       same-origin fetch; JSON body; X-CSRF-Token on every state-changing request; 204 -> null;
 *       an error answer rejects with DASIP.ApiError(status, message, body); 401 sends the user to /login.
 *   DASIP.upload(path, formData, onProgress?) -> Promise<json>     multipart with upload progress
 *   DASIP.el(tag, attrs?, ...children)   build DOM without innerHTML (text is never parsed as HTML)
 *   DASIP.toast(message, kind?)          kind: "info" | "ok" | "warn" | "error"
 *   DASIP.pageData()                     the JSON the server put in <script id="page-data">
 *   DASIP.labelColor(i), DASIP.fmt.*     shared formatting
 *   DASIP.markdown(text) -> DocumentFragment   guidelines as DOM (never HTML): headings, lists, bold, links
 */
(function () {
  "use strict";

  class ApiError extends Error {
    constructor(status, message, body) {
      super(message);
      this.name = "ApiError";
      this.status = status;
      this.body = body;
    }
  }

  function csrfToken() {
    const meta = document.querySelector('meta[name="csrf-token"]');
    return meta ? meta.getAttribute("content") || "" : "";
  }

  function setCsrfToken(token) {
    let meta = document.querySelector('meta[name="csrf-token"]');
    if (!meta) {
      meta = document.createElement("meta");
      meta.setAttribute("name", "csrf-token");
      document.head.appendChild(meta);
    }
    meta.setAttribute("content", token || "");
  }

  // FastAPI answers {"detail": "text"} for our errors and {"detail": [{loc, msg}, ...]} for validation errors.
  function messageFrom(status, body) {
    if (body && typeof body === "object") {
      const d = body.detail !== undefined ? body.detail : body.message;
      if (typeof d === "string") return d;
      if (Array.isArray(d) && d.length) {
        return d.map((e) => {
          const loc = Array.isArray(e.loc) ? e.loc.filter((p) => p !== "body").join(".") : "";
          return (loc ? loc + ": " : "") + (e.msg || JSON.stringify(e));
        }).join("; ");
      }
      if (d && typeof d === "object" && typeof d.message === "string") return d.message;
    }
    if (typeof body === "string" && body.trim() && body.length < 300) return body.trim();
    const names = { 400: "Bad request", 401: "Not logged in", 403: "Not allowed", 404: "Not found",
      409: "Conflict", 413: "Too large", 422: "Invalid input", 429: "Too many attempts" };
    return (names[status] || "Server error") + " (HTTP " + status + ")";
  }

  function loginUrl(expired) {
    const next = window.location.pathname + window.location.search;
    return "/login?next=" + encodeURIComponent(next) + (expired ? "&expired=1" : "");
  }

  let redirecting = false;
  function toLogin() {
    if (redirecting) return;
    redirecting = true;
    toast("Your session has ended: log in again.", "warn");
    setTimeout(() => { window.location.assign(loginUrl(true)); }, 600);
  }

  async function parse(resp) {
    if (resp.status === 204) return null;
    const type = resp.headers.get("content-type") || "";
    if (type.includes("application/json")) {
      try { return await resp.json(); } catch (e) { return null; }
    }
    return await resp.text();
  }

  async function api(method, path, body, options) {
    const opts = options || {};
    const headers = { Accept: "application/json" };
    const init = { method: method, headers: headers, credentials: "same-origin" };
    if (method !== "GET" && method !== "HEAD") headers["X-CSRF-Token"] = csrfToken();
    if (body !== undefined && body !== null) {
      headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    let resp;
    try {
      resp = await fetch(path, init);
    } catch (e) {
      throw new ApiError(0, "The server cannot be reached: check your connection and try again.", null);
    }
    const data = await parse(resp);
    if (resp.ok) return data;
    // A login in another tab replaces the session cookie, and with it the CSRF token this page holds:
    // fetch the current token once and send the request again.
    if (resp.status === 403 && !opts.csrfRetried && /csrf/i.test(messageFrom(403, data)) && init.headers["X-CSRF-Token"] !== undefined) {
      try {
        const me = await api("GET", "/api/auth/me", undefined, { noRedirect: true });
        if (me && me.csrf_token) {
          setCsrfToken(me.csrf_token);
          return await api(method, path, body, Object.assign({}, opts, { csrfRetried: true }));
        }
      } catch (e) { /* fall through to the original error */ }
    }
    if (resp.status === 401 && !opts.noRedirect) toLogin();
    throw new ApiError(resp.status, messageFrom(resp.status, data), data);
  }

  // XMLHttpRequest, not fetch: only XHR reports upload progress.
  function upload(path, formData, onProgress) {
    return new Promise((resolve, reject) => {
      const xhr = new XMLHttpRequest();
      xhr.open("POST", path);
      xhr.setRequestHeader("X-CSRF-Token", csrfToken());
      xhr.setRequestHeader("Accept", "application/json");
      xhr.withCredentials = true;
      if (onProgress) xhr.upload.onprogress = (ev) => { if (ev.lengthComputable) onProgress(ev.loaded / ev.total); };
      xhr.onerror = () => reject(new ApiError(0, "The upload was interrupted: check your connection.", null));
      xhr.onload = () => {
        let data = xhr.responseText;
        try { data = JSON.parse(xhr.responseText); } catch (e) { /* keep text */ }
        if (xhr.status >= 200 && xhr.status < 300) { resolve(data); return; }
        if (xhr.status === 401) toLogin();
        reject(new ApiError(xhr.status, messageFrom(xhr.status, data), data));
      };
      xhr.send(formData);
    });
  }

  function el(tag, attrs) {
    const node = document.createElement(tag);
    if (attrs) {
      for (const [k, v] of Object.entries(attrs)) {
        if (v === undefined || v === null || v === false) continue;
        if (k === "class") node.className = v;
        else if (k === "text") node.textContent = v;
        else if (k === "style" && typeof v === "object") {
          // Custom properties ("--chip") only take effect through setProperty.
          for (const [name, value] of Object.entries(v)) {
            if (value === undefined || value === null) continue;
            if (name.startsWith("--")) node.style.setProperty(name, value);
            else node.style[name] = value;
          }
        }
        else if (k === "dataset") Object.assign(node.dataset, v);
        else if (k.startsWith("on") && typeof v === "function") node.addEventListener(k.slice(2), v);
        else if (v === true) node.setAttribute(k, "");
        else node.setAttribute(k, String(v));
      }
    }
    for (let i = 2; i < arguments.length; i++) append(node, arguments[i]);
    return node;
  }
  function append(node, child) {
    if (child === undefined || child === null || child === false) return;
    if (Array.isArray(child)) { child.forEach((c) => append(node, c)); return; }
    node.appendChild(child instanceof Node ? child : document.createTextNode(String(child)));
  }

  function toast(message, kind, ms) {
    let box = document.getElementById("toasts");
    if (!box) {
      box = el("div", { id: "toasts", role: "status", "aria-live": "polite" });
      document.body.appendChild(box);
    }
    const t = el("div", { class: "toast " + (kind || "info"), text: message });
    box.appendChild(t);
    setTimeout(() => t.remove(), ms || (kind === "error" ? 6000 : 3000));
    while (box.children.length > 4) box.firstChild.remove();
    return t;
  }

  function pageData() {
    const node = document.getElementById("page-data");
    if (!node) return {};
    try { return JSON.parse(node.textContent || "{}"); } catch (e) { return {}; }
  }

  function labelColor(index) {
    if (index === null || index === undefined || index < 0) return "var(--label-unsure)";
    return "var(--label-" + (index % 8) + ")";
  }

  const fmt = {
    int(n) { return n === null || n === undefined ? "–" : Number(n).toLocaleString("en-US"); },
    fixed(x, digits) {
      if (x === null || x === undefined || Number.isNaN(Number(x))) return "–";
      return Number(x).toFixed(digits === undefined ? 2 : digits);
    },
    // a difference: "+1.5", "-0.7", "+0.0" (the sign always shown)
    signed(x, digits) {
      const text = fmt.fixed(x, digits);
      return text === "–" || Number(x) < 0 ? text : "+" + text;
    },
    pct(x, digits) {
      if (x === null || x === undefined || Number.isNaN(Number(x))) return "–";
      return (100 * Number(x)).toFixed(digits === undefined ? 0 : digits) + "%";
    },
    date(s) {
      if (!s) return "–";
      const d = new Date(s);
      return Number.isNaN(d.getTime()) ? String(s) : d.toLocaleString("en-GB", { dateStyle: "medium", timeStyle: "short" });
    },
  };

  // Keys typed into a form field belong to the field, not to page shortcuts.
  function isTyping(ev) {
    const t = ev.target;
    if (!t || !t.tagName) return false;
    const tag = t.tagName.toLowerCase();
    return tag === "input" || tag === "textarea" || tag === "select" || t.isContentEditable;
  }

  function setupUserMenu() {
    const wrap = document.querySelector(".user-menu");
    if (!wrap) return;
    const button = wrap.querySelector("button");
    const menu = wrap.querySelector(".menu");
    button.addEventListener("click", (ev) => {
      ev.stopPropagation();
      menu.hidden = !menu.hidden;
      button.setAttribute("aria-expanded", String(!menu.hidden));
    });
    document.addEventListener("click", () => { menu.hidden = true; button.setAttribute("aria-expanded", "false"); });
    const logout = wrap.querySelector("[data-logout]");
    if (logout) {
      logout.addEventListener("click", async (ev) => {
        ev.preventDefault();
        try { await api("POST", "/api/auth/logout", undefined, { noRedirect: true }); } catch (e) { /* gone anyway */ }
        window.location.assign("/login");
      });
    }
  }

  // Markdown for guidelines and label descriptions, built as DOM nodes: text only ever becomes text nodes, so
  // nothing a writer types is parsed as HTML. Blocks: # to ### headings, "-"/"*" and "1." lists, paragraphs
  // (blank lines between). Inline: **bold**, *italic* or _italic_, `code`, [text](url) for http(s) and
  // same-site URLs only (anything else stays plain text).
  function inlineMarkdown(text) {
    const out = [];
    const re = /(\*\*([^*]+)\*\*)|(`([^`]+)`)|(\[([^\]]+)\]\(([^)\s]+)\))|(\*([^*]+)\*)|(\b_([^_]+)_\b)/g;
    let last = 0;
    let m;
    while ((m = re.exec(text)) !== null) {
      if (m.index > last) out.push(text.slice(last, m.index));
      if (m[1]) out.push(el("strong", { text: m[2] }));
      else if (m[3]) out.push(el("code", { text: m[4] }));
      else if (m[5]) {
        const url = m[7];
        const safe = /^(https?:\/\/|\/(?!\/)|#)/i.test(url);
        out.push(safe ? el("a", { href: url, text: m[6], rel: "noopener noreferrer", target: /^https?:/i.test(url) ? "_blank" : null }) : m[0]);
      } else if (m[8]) out.push(el("em", { text: m[9] }));
      else if (m[10]) out.push(el("em", { text: m[11] }));
      last = re.lastIndex;
    }
    if (last < text.length) out.push(text.slice(last));
    return out;
  }

  function markdown(source) {
    const root = document.createDocumentFragment();
    const lines = String(source || "").replace(/\r\n?/g, "\n").split("\n");
    let para = [];
    let list = null;
    const flush = () => {
      if (para.length) root.appendChild(el("p", {}, inlineMarkdown(para.join(" "))));
      para = [];
    };
    for (const raw of lines) {
      const line = raw.trimEnd();
      const heading = /^(#{1,3})\s+(.*)$/.exec(line);
      const bullet = /^\s*[-*]\s+(.*)$/.exec(line);
      const numbered = /^\s*\d+[.)]\s+(.*)$/.exec(line);
      if (!line.trim()) { flush(); list = null; continue; }
      if (heading) {
        flush(); list = null;
        root.appendChild(el("h" + (heading[1].length + 1), {}, inlineMarkdown(heading[2])));
      } else if (bullet || numbered) {
        flush();
        const tag = bullet ? "ul" : "ol";
        if (!list || list.tagName.toLowerCase() !== tag) { list = el(tag, {}); root.appendChild(list); }
        list.appendChild(el("li", {}, inlineMarkdown((bullet || numbered)[1])));
      } else if (list && /^\s+/.test(raw) && list.lastChild) {
        list.lastChild.append(" ", ...inlineMarkdown(line.trim()));  // a wrapped list item
      } else {
        list = null;
        para.push(line.trim());
      }
    }
    flush();
    return root;
  }

  document.addEventListener("DOMContentLoaded", setupUserMenu);

  window.DASIP = {
    ApiError, api, upload, el, toast, pageData, labelColor, fmt, isTyping, csrfToken, setCsrfToken, loginUrl,
    messageFrom, markdown,
  };
})();
