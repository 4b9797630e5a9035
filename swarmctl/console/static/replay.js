// Replay of a recorded flight (GET /api/replay, docs/console.md): frames, play/pause, speed.

// A recorded phase from a tlog is "armed OFFBOARD" / "disarmed AUTO.LOITER": its armed
// flag, its mode, and the nearest flight state (for the colour), by the mode's name.
const RECORDED = /^(armed|disarmed)\s+(.*)$/i;

export function recordedPhase(text, altitude) {
  const m = RECORDED.exec(text || "");
  if (!m) return { phase: text ?? null, mode: null, armed: null };
  const armed = m[1].toLowerCase() === "armed";
  const mode = m[2];
  const u = mode.toUpperCase();
  let phase;
  if (!armed) phase = Number.isFinite(altitude) && altitude > 0.5 ? "failed" : "landed";
  else if (u.includes("LAND")) phase = "landing";
  else if (u.includes("RTL") || u.includes("RETURN")) phase = "returning";
  else if (u.includes("TAKEOFF")) phase = "taking_off";
  else if (u.includes("LOITER") || u.includes("HOLD") || u.includes("BRAKE")) phase = "holding";
  else if (u.includes("OFFBOARD") || u.includes("GUIDED")) phase = "flocking";
  else phase = "active";
  return { phase, mode, armed };
}
export class ReplayPlayer {
  constructor(data, ids) {
    this.data = data;
    this.ids = ids;
    this.times = data.time_s || [];
    this.T = this.times.length;
    this.k = 0;
    this.t = this.T ? this.times[0] : 0;
    this.playing = false;
    this.speed = 1;
    this.events = (data.events || []).slice().sort((a, b) => a.time_s - b.time_s);
    // the first frame each vehicle is armed in (before it, a disarmed vehicle is in preflight)
    this.firstArmed = ids.map((_, i) => {
      if (!data.phase) return 0;
      for (let k = 0; k < this.T; k += 1) {
        const p = data.phase[k] && data.phase[k][i];
        if (p && /^armed\b/i.test(p)) return k;
      }
      return this.T;
    });
  }

  get duration() {
    return this.T ? this.times[this.T - 1] - this.times[0] : 0;
  }

  // last frame at or before time t
  frameAt(t) {
    let lo = 0, hi = this.T - 1;
    if (hi < 0) return 0;
    if (t >= this.times[hi]) return hi;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (this.times[mid] <= t) lo = mid; else hi = mid - 1;
    }
    return lo;
  }

  seek(k) {
    this.k = Math.max(0, Math.min(this.T - 1, k | 0));
    this.t = this.T ? this.times[this.k] : 0;
  }

  play() {
    if (!this.T) return;
    if (this.k >= this.T - 1) this.seek(0); // at the end: from the start again
    this.playing = true;
  }

  pause() {
    this.playing = false;
  }

  // advances by a wall-clock step; true when the frame changed
  advance(dtWallS) {
    if (!this.playing || !this.T) return false;
    const before = this.k;
    this.t += dtWallS * this.speed;
    this.k = this.frameAt(this.t);
    if (this.k >= this.T - 1) {
      this.k = this.T - 1;
      this.t = this.times[this.k];
      this.playing = false;
    }
    return this.k !== before;
  }

  position(k, i) {
    const p = this.data.position_ne_m[k] && this.data.position_ne_m[k][i];
    return p || null;
  }

  _heading(k, i) {
    const p = this.position(k, i);
    if (!p) return null;
    for (let j = k - 1; j >= 0 && this.times[k] - this.times[j] <= 3; j -= 1) {
      const q = this.position(j, i);
      if (!q) break;
      const dn = p[0] - q[0], de = p[1] - q[1];
      if (dn * dn + de * de > 0.04) return ((Math.atan2(de, dn) * 180) / Math.PI + 360) % 360;
    }
    return null;
  }

  _speed(k, i) {
    if (k < 1) return null;
    const p = this.position(k, i), q = this.position(k - 1, i);
    const dt = this.times[k] - this.times[k - 1];
    if (!p || !q || !(dt > 0)) return null;
    return Math.hypot(p[0] - q[0], p[1] - q[1]) / dt;
  }

  // the vehicles at frame k, in the snapshot's field names
  vehicles(k = this.k) {
    const d = this.data;
    return this.ids.map((id, i) => {
      const p = this.position(k, i) || [NaN, NaN];
      const active = d.active ? !!(d.active[k] && d.active[k][i]) : true;
      const altitude = d.altitude_m && d.altitude_m[k] ? d.altitude_m[k][i] : null;
      const recorded = d.phase && d.phase[k] ? d.phase[k][i] : null;
      const r = recorded ? recordedPhase(recorded, altitude) : { phase: active ? "active" : "inactive", mode: null, armed: null };
      if (r.armed === false && k < this.firstArmed[i]) r.phase = "preflight";
      return {
        vehicle_id: id, north_m: p[0], east_m: p[1], altitude_m: altitude,
        phase: r.phase, mode: r.mode, armed: r.armed, recorded_phase: recorded,
        active, heading_deg: this._heading(k, i), speed_m_s: this._speed(k, i),
      };
    });
  }

  // every position of the flight (at most ~2000 samples): the map's extent
  extent() {
    const out = [];
    const stride = Math.max(1, Math.floor(this.T / 200));
    for (let k = 0; k < this.T; k += stride) {
      for (let i = 0; i < this.ids.length; i += Math.max(1, Math.floor(this.ids.length / 10))) {
        const p = this.position(k, i);
        if (p && Number.isFinite(p[0]) && Number.isFinite(p[1])) out.push(p);
      }
      const t = this.target(k);
      if (t && Number.isFinite(t[0]) && Number.isFinite(t[1])) out.push(t);
    }
    return out;
  }

  target(k = this.k) {
    const t = this.data.target_ne_m;
    return t && t[k] ? t[k] : null;
  }

  // fn(n, e) from frame k back over `seconds`, at most ~80 points
  trail(i, seconds, fn, k = this.k) {
    if (seconds <= 0) return;
    let j0 = k;
    while (j0 > 0 && this.times[k] - this.times[j0 - 1] <= seconds) j0 -= 1;
    const stride = Math.max(1, Math.floor((k - j0) / 80));
    for (let j = k; j >= j0; j -= stride) {
      const p = this.position(j, i);
      if (p) fn(p[0], p[1]);
    }
  }

  // number of events at or before the current time (at the last frame: all of them, also
  // those logged after the last recorded position, such as the final disarms)
  eventCount(t = this.t) {
    if (this.T && this.k >= this.T - 1 && t >= this.times[this.T - 1]) return this.events.length;
    let lo = 0, hi = this.events.length;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.events[mid].time_s <= t) lo = mid + 1; else hi = mid;
    }
    return lo;
  }
}
