// Live telemetry over the authenticated WebSocket /api/v1/sessions/{id}/stream.
// Framing (docs/CONTRACTS.md): a JSON header listing the channels, then binary frames
// <u32 seq, u16 rows, u16 cols, f64 wall_s[rows], f32 values[rows*cols]>, JSON status messages.
// A dropped connection reconnects with backoff and resumes from the newest sample.

import { API, token } from "./api.js";

// Close codes after which reconnecting cannot help.
const FINAL_CODES = new Set([4401, 4403, 4404, 4410]);

export class TelemetryStream {
  constructor(sessionId, handlers) {
    this.sessionId = sessionId;
    this.h = handlers;
    this.ws = null;
    this.channels = [];
    this.ended = false;
    this.stopped = false;
    this.attempt = 0;
    this.timer = null;
    this.stats = { frames: 0, rows: 0, reconnects: 0, lastSeq: 0, gaps: 0 };
  }

  url() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    return `${proto}//${location.host}${API}/sessions/${this.sessionId}/stream`;
  }

  connect() {
    if (this.stopped) return;
    const ws = new WebSocket(this.url());
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.h.onState?.("connecting");
    // The token goes in the first message, not the URL, so it stays out of access logs.
    ws.onopen = () => ws.send(JSON.stringify({ token: token() }));
    ws.onmessage = (ev) => this._message(ev.data);
    ws.onclose = (ev) => this._closed(ev);
  }

  _message(data) {
    if (typeof data === "string") {
      const msg = JSON.parse(data);
      if (msg.type === "header") {
        this.channels = msg.channels;
        this.attempt = 0;
        this.h.onState?.("live");
        this.h.onHeader?.(msg);
      } else if (msg.type === "status") {
        this.h.onStatus?.(msg);
      } else if (msg.type === "end") {
        this.ended = true;
        this.h.onEnd?.(msg);
      }
      return;
    }
    const view = new DataView(data);
    const seq = view.getUint32(0, true);
    const rows = view.getUint16(4, true);
    const cols = view.getUint16(6, true);
    const wall = new Float64Array(data, 8, rows);
    const values = new Float32Array(data, 8 + 8 * rows, rows * cols);
    if (this.stats.lastSeq && seq !== this.stats.lastSeq + 1) this.stats.gaps += 1;
    this.stats.lastSeq = seq;
    this.stats.frames += 1;
    this.stats.rows += rows;
    this.h.onFrame?.({ seq, rows, cols, wall, values });
  }

  _closed(ev) {
    this.ws = null;
    if (this.stopped) return;
    if (this.ended || FINAL_CODES.has(ev.code)) {
      this.h.onState?.(this.ended ? "ended" : "refused", ev);
      return;
    }
    // Exponential backoff with jitter: 0.25 s, 0.5 s, 1 s ... capped at 5 s.
    const delay = Math.min(5000, 250 * 2 ** this.attempt) * (0.8 + 0.4 * Math.random());
    this.attempt += 1;
    this.stats.reconnects += 1;
    this.h.onState?.("reconnecting", ev);
    this.timer = setTimeout(() => this.connect(), delay);
  }

  // Simulate a network drop (tests): the client reconnects as after a real one.
  drop() {
    if (this.ws) this.ws.close(4000, "dropped by client");
  }

  close() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close(1000, "page left");
  }
}
