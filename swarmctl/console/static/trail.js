// A fixed-size ring buffer of (time, north, east) per vehicle: no allocation per sample.
export class Trail {
  constructor(capacity = 160, minStepS = 0.1) {
    this.cap = capacity;
    this.minStepS = minStepS;
    this.t = new Float64Array(capacity);
    this.n = new Float32Array(capacity);
    this.e = new Float32Array(capacity);
    this.head = 0; // next slot to write
    this.size = 0;
  }

  clear() {
    this.head = 0;
    this.size = 0;
  }

  push(t, n, e) {
    if (this.size > 0) {
      const last = (this.head - 1 + this.cap) % this.cap;
      if (t < this.t[last]) this.clear(); // time went backwards (a new flight): start again
      else if (t - this.t[last] < this.minStepS) {
        this.n[last] = n; // keep the newest position, at most one sample per step
        this.e[last] = e;
        return;
      }
    }
    this.t[this.head] = t;
    this.n[this.head] = n;
    this.e[this.head] = e;
    this.head = (this.head + 1) % this.cap;
    if (this.size < this.cap) this.size += 1;
  }

  // Calls fn(n, e) from the newest sample back to the oldest within `seconds` of `now`.
  forEachRecent(now, seconds, fn) {
    for (let k = 1; k <= this.size; k += 1) {
      const i = (this.head - k + this.cap) % this.cap;
      if (now - this.t[i] > seconds) break;
      fn(this.n[i], this.e[i]);
    }
  }
}
