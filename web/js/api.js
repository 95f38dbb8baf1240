// The shore's REST API (docs/shore.md), as the dashboard uses it. The session is the
// HttpOnly cookie set by login, so no token is ever handled by page code.

export class ApiError extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

function query(params) {
  const search = new URLSearchParams();
  for (const [key, value] of Object.entries(params)) {
    if (value !== undefined && value !== null) search.set(key, String(value));
  }
  const text = search.toString();
  return text ? `?${text}` : "";
}

async function request(method, path, body) {
  const init = { method, credentials: "same-origin", headers: {} };
  if (body !== undefined) {
    init.headers["content-type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch (error) {
    throw new ApiError(0, "network", `shore unreachable: ${error.message}`);
  }
  if (!response.ok) {
    let code = `http_${response.status}`;
    let message = response.statusText || "request failed";
    try {
      const json = await response.json();
      code = json.error.code;
      message = json.error.message;
    } catch {
      // not the API's JSON error shape (e.g. a proxy's page): keep the status text
    }
    throw new ApiError(response.status, code, message);
  }
  if (response.status === 204) return null;
  return response.json();
}

const robotPath = (robotId) => `/api/v1/robots/${encodeURIComponent(robotId)}`;

export const api = {
  login: (username, password) => request("POST", "/api/v1/auth/login", { username, password }),
  logout: () => request("POST", "/api/v1/auth/logout"),
  me: () => request("GET", "/api/v1/auth/me"),
  robots: () => request("GET", "/api/v1/robots"),
  missions: (robotId) => request("GET", `${robotPath(robotId)}/missions`),
  /** One page of track history by seq; pass the previous page's next_after_seq. */
  tracks: (robotId, fromUs, toUs, afterSeq) =>
    request("GET", `${robotPath(robotId)}/tracks${query({ from_us: fromUs, to_us: toUs, limit: 10000, after_seq: afterSeq })}`),
  frames: (robotId, fromUs, toUs) =>
    request("GET", `${robotPath(robotId)}/frames${query({ from_us: fromUs, to_us: toUs, limit: 10000 })}`),
  /** Sends a CommandAction and resolves with the CommandResult (the robot's ack). */
  command: (robotId, action) => request("POST", `${robotPath(robotId)}/commands`, action),
  audit: (limit = 100) => request("GET", `/api/v1/commands${query({ limit })}`),
  events: (limit = 100) => request("GET", `/api/v1/events${query({ limit })}`),
  exportUrl: (robotId, format, fromUs, toUs) =>
    `${robotPath(robotId)}/tracks/export${query({ format, from_us: fromUs, to_us: toUs })}`,
};
