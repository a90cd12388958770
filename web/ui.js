// DOM helpers shared by the panels: nodes built from text (never HTML from server strings),
// number formatting, and the error box that follows the control the user touched.

export const $ = (id) => document.getElementById(id);

/** An element with attributes/properties and children (strings become text nodes). */
export function el(tag, props = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
}

/** A number with `d` decimals, or an en dash when there is none. */
export function fmt(x, d = 1) {
  return Number.isFinite(x) ? x.toFixed(d) : "–";
}

const errorBox = () => $("error");
let errorHome = null;

/** Shows an error from an action; beside `anchor` (the control used) when the panel is narrow,
 *  so on a phone it appears where the finger is rather than off-screen above. */
export function showError(message, anchor) {
  const box = errorBox();
  if (!errorHome) errorHome = { parent: box.parentNode, next: box.nextSibling };
  box.textContent = message;
  box.hidden = false;
  const row = anchor && anchor.closest ? anchor.closest(".buttons, .row, section") : null;
  if (row && window.matchMedia("(max-width: 800px)").matches) row.after(box);
  else errorHome.parent.insertBefore(box, errorHome.next);
}

/** Clears the action error (after any action that succeeds). */
export function clearError() {
  errorBox().hidden = true;
}

/** Sets a button's enabled state, with the reason it cannot act as its tooltip. */
export function enable(button, reason) {
  button.disabled = Boolean(reason);
  button.title = reason || button.dataset.title || "";
}
