// The vehicle table: one row per vehicle, built once and updated in place. Only the rows
// in (or near) the scrolled view are written (a row scrolled into view is brought up to
// date at once), and a cell only when its text changes; each row is its own layout
// (console.css), so an update costs the rows on screen: a 250-row <table> laid out whole
// took ~100 ms a time in software-rendered Chromium, 4 times a second.
import { phaseColour } from "./phases.js";

const ACTION_LABELS = { hold: "Hold", resume: "Resume", land: "Land", rtl: "Return" };
const ACTION_SHORT = { hold: "H", resume: "R", land: "L", rtl: "T" };
export const ACTIONS = ["hold", "resume", "land", "rtl"];

const FIELDS = [
  ["phase", (v) => v.phase ?? "–"],
  ["mode", (v) => v.mode ?? "–"],
  ["armed", (v) => (v.armed === true ? "yes" : v.armed === false ? "no" : "–")],
  ["altitude_m", (v) => num(v.altitude_m, 1)],
  ["speed_m_s", (v) => num(v.speed_m_s, 1)],
  ["link_quality", (v) => (Number.isFinite(v.link_quality) ? `${Math.round(v.link_quality * 100)}%` : "–")],
  ["telemetry_age_s", (v) => ms(v.telemetry_age_s)],
  ["rtt_s", (v) => ms(v.rtt_s)],
  ["guard_interventions", (v) => (Number.isFinite(v.guard_interventions) ? String(v.guard_interventions) : "–")],
];

function ms(seconds) {
  return Number.isFinite(seconds) ? (seconds * 1000).toFixed(seconds < 0.1 ? 1 : 0) : "–";
}

function num(x, digits) {
  return Number.isFinite(x) ? x.toFixed(digits) : "–";
}

export class VehicleTable {
  constructor(table, onCommand, scrollRoot) {
    this.tbody = table.tBodies[0];
    this.onCommand = onCommand;
    this.rows = new Map(); // id -> {tr, cells: {field: td}, last: {field: text}, phase}
    this.visible = new Set();
    this.latest = null; // the vehicles of the last update, for rows that come into view
    this.observer = new IntersectionObserver((entries) => {
      const shown = [];
      for (const entry of entries) {
        const id = entry.target.dataset.vehicle;
        if (entry.isIntersecting) { this.visible.add(id); shown.push(id); } else this.visible.delete(id);
      }
      if (this.latest) for (const id of shown) this._updateRow(id, this.latest);
    }, { root: scrollRoot || null, rootMargin: "300px 0px" });
    this.tbody.addEventListener("click", (ev) => {
      const button = ev.target.closest("button[data-action]");
      const tr = ev.target.closest("tr[data-vehicle]");
      if (button && tr && !button.disabled) this.onCommand(button.dataset.action, tr.dataset.vehicle);
    });
  }

  setVehicles(ids) {
    this.observer.disconnect();
    this.tbody.textContent = "";
    this.rows.clear();
    this.visible.clear();
    this.latest = null;
    const frag = document.createDocumentFragment();
    for (const id of ids) {
      const tr = document.createElement("tr");
      tr.dataset.vehicle = id;
      const idCell = document.createElement("td");
      idCell.dataset.field = "vehicle_id";
      const swatch = document.createElement("span");
      swatch.className = "swatch";
      idCell.append(swatch, document.createTextNode(id));
      tr.append(idCell);
      const cells = {};
      for (const [field] of FIELDS) {
        const td = document.createElement("td");
        td.dataset.field = field;
        td.textContent = "–";
        tr.append(td);
        cells[field] = td;
      }
      const cmd = document.createElement("td");
      cmd.className = "cmd-col";
      for (const action of ACTIONS) {
        const b = document.createElement("button");
        b.type = "button";
        b.dataset.action = action;
        b.textContent = ACTION_SHORT[action];
        b.title = `${ACTION_LABELS[action]} ${id}`;
        cmd.append(b);
      }
      tr.append(cmd);
      frag.append(tr);
      this.rows.set(id, { tr, swatch, cells, last: {}, phase: null, flags: "" });
    }
    this.tbody.append(frag);
    for (const row of this.rows.values()) this.observer.observe(row.tr);
  }

  // vehicles: Map id -> vehicle object (the snapshot's fields)
  update(vehicles) {
    this.latest = vehicles;
    for (const id of this.visible) this._updateRow(id, vehicles);
  }

  _updateRow(id, vehicles) {
    const row = this.rows.get(id);
    const v = vehicles.get(id);
    if (row && v) {
      for (const [field, format] of FIELDS) {
        const text = format(v);
        if (row.last[field] !== text) {
          row.cells[field].textContent = text;
          row.last[field] = text;
        }
      }
      if (row.phase !== v.phase) {
        row.phase = v.phase;
        row.tr.dataset.phase = v.phase ?? "";
        row.swatch.style.background = phaseColour(v.phase);
      }
      const flags = [v.stale && "stale", v.lost && "lost", v.crashed && "crashed", v.arrived && "arrived"]
        .filter(Boolean).join(" ");
      if (row.flags !== flags) {
        row.flags = flags;
        row.tr.className = flags;
      }
    }
  }

  // enabled: action -> bool; title: action -> tooltip when disabled
  setCommandState(enabled, why) {
    for (const [id, row] of this.rows) {
      for (const b of row.tr.querySelectorAll("button[data-action]")) {
        const ok = enabled(b.dataset.action);
        b.disabled = !ok;
        b.title = ok ? `${ACTION_LABELS[b.dataset.action]} ${id}` : why(b.dataset.action);
      }
    }
  }
}
