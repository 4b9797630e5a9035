// The event log: newest at the top, capped.
export class EventLog {
  constructor(list, cap = 500) {
    this.list = list;
    this.cap = cap;
    this.seen = new Set();
    this.count = 0;
  }

  clear() {
    this.list.textContent = "";
    this.seen.clear();
    this.count = 0;
  }

  _item(ev) {
    const li = document.createElement("li");
    li.dataset.level = ev.level || "info";
    const t = document.createElement("time");
    t.textContent = Number.isFinite(ev.time_s) ? `${ev.time_s.toFixed(1)} s` : "";
    const text = document.createElement("span");
    text.textContent = ev.text;
    li.append(t, text);
    return li;
  }

  // adds an event at the top (an event already shown, same time and text, is skipped)
  // (local: a line of this page's own, e.g. a command's reply: never de-duplicated)
  add(ev, local = false) {
    if (!local) {
      const key = `${ev.time_s}|${ev.level}|${ev.text}`;
      if (this.seen.has(key)) return;
      this.seen.add(key);
    }
    this.list.prepend(this._item(ev));
    this.count += 1;
    while (this.list.childElementCount > this.cap) this.list.lastElementChild.remove();
    if (this.seen.size > 4 * this.cap) this.seen = new Set([...this.seen].slice(-2 * this.cap));
  }

  // replaces the log by these events (oldest first)
  show(events) {
    this.clear();
    const frag = document.createDocumentFragment();
    const from = Math.max(0, events.length - this.cap);
    for (let i = events.length - 1; i >= from; i -= 1) frag.append(this._item(events[i]));
    this.list.append(frag);
    this.count = events.length;
  }
}
