// The map: a 2-D canvas in the mission frame (metres, north up, east right).
// One canvas, batched paths per colour: smooth with hundreds of vehicles and trails.
import { phaseColour } from "./phases.js";
import { TileLayer } from "./tiles.js";

const MIN_SCALE = 0.02; // px per metre
const MAX_SCALE = 400;

function niceLength(target) {
  const p = Math.pow(10, Math.floor(Math.log10(target)));
  for (const m of [1, 2, 5, 10]) if (m * p >= target) return m * p;
  return 10 * p;
}

function formatMetres(m) {
  return m >= 1000 ? `${m / 1000} km` : `${m} m`;
}

export class MapView {
  constructor(canvas, onChange) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.onChange = onChange || (() => {});
    this.dpr = window.devicePixelRatio || 1;
    this.width = 1;
    this.height = 1;
    this.centre = [0, 0]; // [north, east] at the canvas centre
    this.scale = 5; // px per metre
    this.userMoved = false;
    this.fitted = false;
    this.world = { obstacles: [], points: [], geofence: null, waypoints: [] };
    this.tiles = null;
    this.showLabels = true;
    this._listen();
    this.resize();
    new ResizeObserver(() => this.resize()).observe(canvas);
  }

  setWorld(hello) {
    this.world = {
      obstacles: hello.obstacles || [],
      points: hello.obstacle_points_ne_m || [],
      geofence: hello.geofence || null,
      waypoints: hello.waypoints || [],
    };
    // Tiles only when the server names a tile URL and the mission origin (never otherwise).
    const origin = hello.origin;
    this.tiles = hello.tile_url && origin && Number.isFinite(origin.lat_deg) && Number.isFinite(origin.lon_deg)
      ? new TileLayer(hello.tile_url, origin, () => this.onChange())
      : null;
    this.fitted = false;
  }

  resize() {
    const r = this.canvas.getBoundingClientRect();
    this.dpr = window.devicePixelRatio || 1;
    this.width = Math.max(1, r.width);
    this.height = Math.max(1, r.height);
    this.canvas.width = Math.round(this.width * this.dpr);
    this.canvas.height = Math.round(this.height * this.dpr);
    this.onChange();
  }

  // mission [north, east] -> canvas CSS pixels [x, y]
  toScreen(n, e) {
    return [this.width / 2 + (e - this.centre[1]) * this.scale, this.height / 2 - (n - this.centre[0]) * this.scale];
  }

  toMission(x, y) {
    return [this.centre[0] - (y - this.height / 2) / this.scale, this.centre[1] + (x - this.width / 2) / this.scale];
  }

  worldPoints() {
    const pts = [];
    for (const o of this.world.obstacles) {
      if (o.kind === "circle" && o.centre_ne_m) {
        const [n, e] = o.centre_ne_m;
        const r = o.radius_m || 0;
        pts.push([n - r, e - r], [n + r, e + r]);
      } else if (o.points_ne_m) pts.push(...o.points_ne_m);
    }
    pts.push(...this.world.points);
    if (this.world.geofence && this.world.geofence.polygon_ne_m) pts.push(...this.world.geofence.polygon_ne_m);
    for (const w of this.world.waypoints) {
      const r = w.arrival_radius_m || 0;
      pts.push([w.north_m - r, w.east_m - r], [w.north_m + r, w.east_m + r]);
    }
    return pts;
  }

  // Fit the mission (and the given vehicle positions) in view, with a margin.
  fit(extra = []) {
    const pts = this.worldPoints().concat(extra);
    if (!pts.length) return;
    let n0 = Infinity, n1 = -Infinity, e0 = Infinity, e1 = -Infinity;
    for (const [n, e] of pts) {
      if (!Number.isFinite(n) || !Number.isFinite(e)) continue;
      n0 = Math.min(n0, n); n1 = Math.max(n1, n);
      e0 = Math.min(e0, e); e1 = Math.max(e1, e);
    }
    if (!Number.isFinite(n0)) return;
    const spanN = Math.max(n1 - n0, 10), spanE = Math.max(e1 - e0, 10);
    this.centre = [(n0 + n1) / 2, (e0 + e1) / 2];
    this.scale = Math.min(MAX_SCALE, Math.max(MIN_SCALE, 0.88 * Math.min(this.width / spanE, this.height / spanN)));
    this.fitted = true;
    this.onChange();
  }

  _listen() {
    const c = this.canvas;
    let drag = null;
    c.addEventListener("pointerdown", (ev) => {
      drag = { x: ev.clientX, y: ev.clientY, centre: this.centre.slice() };
      c.setPointerCapture(ev.pointerId);
      c.classList.add("dragging");
    });
    c.addEventListener("pointermove", (ev) => {
      if (!drag) return;
      const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
      this.centre = [drag.centre[0] + dy / this.scale, drag.centre[1] - dx / this.scale];
      this.userMoved = true;
      this.onChange();
    });
    const end = (ev) => {
      if (drag && c.hasPointerCapture(ev.pointerId)) c.releasePointerCapture(ev.pointerId);
      drag = null;
      c.classList.remove("dragging");
    };
    c.addEventListener("pointerup", end);
    c.addEventListener("pointercancel", end);
    c.addEventListener("wheel", (ev) => {
      ev.preventDefault();
      const r = c.getBoundingClientRect();
      const x = ev.clientX - r.left, y = ev.clientY - r.top;
      const before = this.toMission(x, y);
      const k = Math.exp(-ev.deltaY * (ev.deltaMode === 1 ? 0.05 : 0.0015));
      this.scale = Math.min(MAX_SCALE, Math.max(MIN_SCALE, this.scale * k));
      const after = this.toMission(x, y);
      this.centre = [this.centre[0] + before[0] - after[0], this.centre[1] + before[1] - after[1]];
      this.userMoved = true;
      this.onChange();
    }, { passive: false });
  }

  // scene: {vehicles: [{id, north_m, east_m, heading_deg, phase, crashed, lost, stale}],
  //         trail(i, fn) -> calls fn(n, e) newest first, target_ne_m, sensed_ne_m}
  draw(scene) {
    const ctx = this.ctx;
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.fillStyle = "#f4f5f2";
    ctx.fillRect(0, 0, this.width, this.height);
    if (this.tiles) this.tiles.draw(ctx, this);
    this._grid(ctx);
    this._geofence(ctx);
    this._obstacles(ctx);
    this._waypoints(ctx, scene.waypoint_index);
    if (scene.sensed_ne_m && scene.sensed_ne_m.length) this._points(ctx, scene.sensed_ne_m, "#e65100", 2.2);
    if (scene.trail) this._trails(ctx, scene);
    this._vehicles(ctx, scene.vehicles || []);
    if (scene.target_ne_m) this._target(ctx, scene.target_ne_m);
    this._scaleBar(ctx);
    this._northArrow(ctx);
  }

  _grid(ctx) {
    const step = niceLength(60 / this.scale);
    const [nTop, eLeft] = this.toMission(0, 0);
    const [nBottom, eRight] = this.toMission(this.width, this.height);
    ctx.beginPath();
    for (let e = Math.ceil(eLeft / step) * step; e <= eRight; e += step) {
      const [x] = this.toScreen(0, e);
      ctx.moveTo(Math.round(x) + 0.5, 0); ctx.lineTo(Math.round(x) + 0.5, this.height);
    }
    for (let n = Math.ceil(nBottom / step) * step; n <= nTop; n += step) {
      const [, y] = this.toScreen(n, 0);
      ctx.moveTo(0, Math.round(y) + 0.5); ctx.lineTo(this.width, Math.round(y) + 0.5);
    }
    ctx.strokeStyle = "rgba(0,0,0,0.06)";
    ctx.lineWidth = 1;
    ctx.stroke();
    // the mission origin
    const [ox, oy] = this.toScreen(0, 0);
    ctx.beginPath();
    ctx.moveTo(ox - 6, oy); ctx.lineTo(ox + 6, oy); ctx.moveTo(ox, oy - 6); ctx.lineTo(ox, oy + 6);
    ctx.strokeStyle = "rgba(0,0,0,0.35)";
    ctx.stroke();
  }

  _polygonPath(ctx, pts) {
    pts.forEach(([n, e], i) => {
      const [x, y] = this.toScreen(n, e);
      if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
    });
    ctx.closePath();
  }

  _geofence(ctx) {
    const g = this.world.geofence;
    if (!g || !g.polygon_ne_m || g.polygon_ne_m.length < 3) return;
    ctx.beginPath();
    this._polygonPath(ctx, g.polygon_ne_m);
    ctx.setLineDash([8, 5]);
    ctx.strokeStyle = "#c62828";
    ctx.lineWidth = 1.5;
    ctx.stroke();
    ctx.setLineDash([]);
  }

  _obstacles(ctx) {
    ctx.beginPath();
    for (const o of this.world.obstacles) {
      if (o.kind === "circle" && o.centre_ne_m) {
        const [x, y] = this.toScreen(o.centre_ne_m[0], o.centre_ne_m[1]);
        ctx.moveTo(x + o.radius_m * this.scale, y);
        ctx.arc(x, y, Math.max(1, o.radius_m * this.scale), 0, 2 * Math.PI);
      } else if (o.points_ne_m && o.points_ne_m.length >= 2) {
        this._polygonPath(ctx, o.points_ne_m);
      }
    }
    ctx.fillStyle = "rgba(66,66,66,0.55)";
    ctx.fill();
    ctx.strokeStyle = "#333";
    ctx.lineWidth = 1;
    ctx.stroke();
    if (this.world.points.length) this._points(ctx, this.world.points, "#333", 1.8);
  }

  _points(ctx, pts, colour, r) {
    ctx.beginPath();
    for (const [n, e] of pts) {
      const [x, y] = this.toScreen(n, e);
      ctx.moveTo(x + r, y);
      ctx.arc(x, y, r, 0, 2 * Math.PI);
    }
    ctx.fillStyle = colour;
    ctx.fill();
  }

  _waypoints(ctx, current) {
    const wps = this.world.waypoints;
    if (!wps.length) return;
    ctx.beginPath();
    wps.forEach((w, i) => {
      const [x, y] = this.toScreen(w.north_m, w.east_m);
      if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
    });
    ctx.strokeStyle = "rgba(21,101,192,0.35)";
    ctx.setLineDash([3, 4]);
    ctx.lineWidth = 1;
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.font = "12px system-ui, sans-serif";
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    wps.forEach((w, i) => {
      const [x, y] = this.toScreen(w.north_m, w.east_m);
      const r = Math.max(3, (w.arrival_radius_m || 0) * this.scale);
      ctx.beginPath();
      ctx.arc(x, y, r, 0, 2 * Math.PI);
      ctx.fillStyle = i === current ? "rgba(21,101,192,0.16)" : "rgba(21,101,192,0.06)";
      ctx.fill();
      ctx.strokeStyle = "#1565c0";
      ctx.lineWidth = i === current ? 2 : 1;
      ctx.stroke();
      ctx.fillStyle = "#0d47a1";
      ctx.fillText(`${i + 1} ${w.name || ""}`, x + r * 0.72 + 3, y - r * 0.72 - 1);
    });
  }

  _target(ctx, [n, e]) {
    const [x, y] = this.toScreen(n, e);
    ctx.beginPath();
    ctx.arc(x, y, 7, 0, 2 * Math.PI);
    ctx.moveTo(x - 11, y); ctx.lineTo(x + 11, y);
    ctx.moveTo(x, y - 11); ctx.lineTo(x, y + 11);
    ctx.strokeStyle = "#d500f9";
    ctx.lineWidth = 2;
    ctx.stroke();
  }

  _trails(ctx, scene) {
    ctx.beginPath();
    scene.vehicles.forEach((v, i) => {
      let first = true;
      scene.trail(i, (n, e) => {
        const [x, y] = this.toScreen(n, e);
        if (first) { ctx.moveTo(x, y); first = false; } else ctx.lineTo(x, y);
      });
    });
    ctx.strokeStyle = "rgba(38,50,56,0.45)";
    ctx.lineWidth = 1.2;
    ctx.lineJoin = "round";
    ctx.stroke();
  }

  _vehicles(ctx, vehicles) {
    const byColour = new Map();
    const crashed = [];
    for (const v of vehicles) {
      if (!Number.isFinite(v.north_m) || !Number.isFinite(v.east_m)) continue;
      const colour = phaseColour(v.phase);
      if (!byColour.has(colour)) byColour.set(colour, []);
      byColour.get(colour).push(v);
      if (v.crashed) crashed.push(v);
    }
    const size = 8;
    ctx.lineWidth = 1;
    ctx.strokeStyle = "rgba(0,0,0,0.75)";
    for (const [colour, list] of byColour) {
      ctx.beginPath();
      for (const v of list) {
        const [x, y] = this.toScreen(v.north_m, v.east_m);
        if (v.heading_deg === null || v.heading_deg === undefined || !Number.isFinite(v.heading_deg)) {
          ctx.moveTo(x + size * 0.55, y);
          ctx.arc(x, y, size * 0.55, 0, 2 * Math.PI);
        } else {
          const h = (v.heading_deg * Math.PI) / 180; // 0 north (up), 90 east (right)
          const s = Math.sin(h), c = Math.cos(h);
          // nose, left and right tail corners; screen y points down
          ctx.moveTo(x + s * size, y - c * size);
          ctx.lineTo(x - s * size * 0.6 - c * size * 0.55, y + c * size * 0.6 - s * size * 0.55);
          ctx.lineTo(x - s * size * 0.25, y + c * size * 0.25);
          ctx.lineTo(x - s * size * 0.6 + c * size * 0.55, y + c * size * 0.6 + s * size * 0.55);
          ctx.closePath();
        }
      }
      ctx.fillStyle = colour;
      ctx.fill();
      ctx.stroke();
    }
    if (crashed.length) {
      ctx.beginPath();
      for (const v of crashed) {
        const [x, y] = this.toScreen(v.north_m, v.east_m);
        ctx.moveTo(x - 7, y - 7); ctx.lineTo(x + 7, y + 7);
        ctx.moveTo(x + 7, y - 7); ctx.lineTo(x - 7, y + 7);
      }
      ctx.strokeStyle = "#b71c1c";
      ctx.lineWidth = 2.5;
      ctx.stroke();
    }
    if (this.showLabels && (vehicles.length <= 60 || this.scale >= 15)) {
      ctx.font = "11px system-ui, sans-serif";
      ctx.textAlign = "left";
      ctx.textBaseline = "middle";
      ctx.fillStyle = "#212121";
      for (const v of vehicles) {
        if (!Number.isFinite(v.north_m)) continue;
        const [x, y] = this.toScreen(v.north_m, v.east_m);
        if (x < -20 || y < -20 || x > this.width + 20 || y > this.height + 20) continue;
        ctx.fillText(v.id, x + 9, y - 7);
      }
    }
  }

  _scaleBar(ctx) {
    const metres = niceLength(110 / this.scale);
    const px = metres * this.scale;
    const x = 16, y = this.height - 18;
    ctx.fillStyle = "rgba(255,255,255,0.8)";
    ctx.fillRect(x - 6, y - 20, px + 12, 28);
    ctx.beginPath();
    ctx.moveTo(x, y - 6); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 6);
    ctx.moveTo(x + px / 2, y); ctx.lineTo(x + px / 2, y - 4);
    ctx.strokeStyle = "#111";
    ctx.lineWidth = 2;
    ctx.stroke();
    ctx.fillStyle = "#111";
    ctx.font = "12px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "bottom";
    ctx.fillText(formatMetres(metres), x + px / 2, y - 6);
  }

  _northArrow(ctx) {
    const x = this.width - 28, y = 34;
    ctx.beginPath();
    ctx.moveTo(x, y - 16); ctx.lineTo(x + 8, y + 8); ctx.lineTo(x, y + 3); ctx.lineTo(x - 8, y + 8);
    ctx.closePath();
    ctx.fillStyle = "#111";
    ctx.fill();
    ctx.font = "bold 12px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    ctx.fillText("N", x, y + 10);
  }
}
