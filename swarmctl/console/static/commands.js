// The operator's token and commands (docs/console.md "Commands").
const KEY = "swarmctl-console-token";

// The token from the URL's ?token= (then removed from the address bar), else this tab's copy.
export function takeToken() {
  const url = new URL(window.location.href);
  let token = url.searchParams.get("token");
  if (token) {
    try { sessionStorage.setItem(KEY, token); } catch { /* storage off: memory only */ }
    url.searchParams.delete("token");
    history.replaceState(history.state, "", url.pathname + url.search + url.hash);
  } else {
    try { token = sessionStorage.getItem(KEY); } catch { token = null; }
  }
  return token || null;
}

let counter = 0;

// POST /api/command; resolves to {status, body} (body parsed JSON, or an error shape).
export async function sendCommand(token, action, vehicle) {
  counter += 1;
  const id = `web-${Date.now().toString(36)}-${counter}`;
  const headers = { "Content-Type": "application/json" };
  if (token) headers.Authorization = `Bearer ${token}`;
  let response;
  try {
    response = await fetch("/api/command", {
      method: "POST", headers, body: JSON.stringify({ action, vehicle: vehicle ?? null, id }),
    });
  } catch (err) {
    return { status: 0, id, body: { ok: false, code: "network", error: String(err) } };
  }
  let body;
  try { body = await response.json(); } catch {
    body = { ok: false, code: "malformed", error: `HTTP ${response.status} without a JSON body` };
  }
  return { status: response.status, id, body };
}
