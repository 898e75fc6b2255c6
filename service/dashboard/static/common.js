// Shared helpers of the dashboard pages. API data only ever reaches the page through textContent
// and setAttribute (see el()), never as markup.

/** The session's CSRF token (from the page's <meta>). */
export function csrfToken() {
  const meta = document.querySelector('meta[name="csrf-token"]');
  return meta ? meta.getAttribute("content") : "";
}

/** POST a JSON body with the CSRF header; resolves to the JSON answer, rejects with its message. */
export async function postJson(url, body) {
  const response = await fetch(url, {
    method: "POST",
    credentials: "same-origin",
    headers: { "Content-Type": "application/json", "X-CSRF-Token": csrfToken() },
    body: JSON.stringify(body),
  });
  let data = null;
  try {
    data = await response.json();
  } catch (_) {
    data = null;
  }
  if (!response.ok) {
    const message = data && typeof data.message === "string" ? data.message : `request failed (HTTP ${response.status})`;
    const error = new Error(message);
    error.status = response.status;
    error.code = data && typeof data.code === "string" ? data.code : "";
    throw error;
  }
  return data;
}

/** A number for people: 4 significant digits, "—" when missing. */
export function fmt(value, digits = 4) {
  if (value === null || value === undefined || Number.isNaN(value)) return "—";
  const v = Number(value);
  if (v !== 0 && (Math.abs(v) >= 1e5 || Math.abs(v) < 1e-3)) return v.toExponential(digits - 1);
  return String(Number(v.toPrecision(digits)));
}

const URL_ATTRS = new Set(["href", "src"]);

/**
 * Build an HTML element: el("td", {class: "num"}, "text", childNode, ...).
 * Strings become text nodes; href/src must be same-site paths ("/..."), anything else is dropped.
 */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    const text = String(value);
    if (URL_ATTRS.has(name) && !(text.startsWith("/") && !text.startsWith("//"))) continue;
    node.setAttribute(name, value === true ? "" : text);
  }
  for (const child of children) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

/** Wire the sign-out button present on every signed-in page. */
function setUpSignOut() {
  const button = document.getElementById("sign-out");
  if (!button) return;
  button.addEventListener("click", async () => {
    button.disabled = true;
    try {
      const answer = await postJson("/dashboard/logout", {});
      window.location.assign(answer.next || "/dashboard/login");
    } catch (error) {
      button.disabled = false;
      button.textContent = `Sign out failed: ${error.message}`;
    }
  });
}

setUpSignOut();
