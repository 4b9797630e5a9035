// Optional web-map tiles under the mission frame (only when hello.tile_url is set).
// Mission metres -> lat/lon by the local flat-earth approximation about the origin, then
// Web Mercator (EPSG:3857) tile numbers. No request is ever made without a tile URL.
const R = 6378137;
const MAX_CACHE = 256;

export class TileLayer {
  constructor(template, origin, onLoad) {
    this.template = template;
    this.lat0 = origin.lat_deg;
    this.lon0 = origin.lon_deg;
    this.onLoad = onLoad;
    this.cache = new Map();
  }

  latLon(n, e) {
    const lat = this.lat0 + (n / R) * (180 / Math.PI);
    const lon = this.lon0 + (e / (R * Math.cos((this.lat0 * Math.PI) / 180))) * (180 / Math.PI);
    return [lat, lon];
  }

  ne(lat, lon) {
    const n = ((lat - this.lat0) * Math.PI / 180) * R;
    const e = ((lon - this.lon0) * Math.PI / 180) * R * Math.cos((this.lat0 * Math.PI) / 180);
    return [n, e];
  }

  static tileXY(lat, lon, z) {
    const k = 2 ** z;
    const x = ((lon + 180) / 360) * k;
    const r = (lat * Math.PI) / 180;
    const y = ((1 - Math.log(Math.tan(r) + 1 / Math.cos(r)) / Math.PI) / 2) * k;
    return [x, y];
  }

  static tileLatLon(x, y, z) {
    const k = 2 ** z;
    const lon = (x / k) * 360 - 180;
    const lat = (Math.atan(Math.sinh(Math.PI * (1 - (2 * y) / k))) * 180) / Math.PI;
    return [lat, lon];
  }

  image(z, x, y) {
    const key = `${z}/${x}/${y}`;
    let img = this.cache.get(key);
    if (!img) {
      img = new Image();
      img.onload = () => this.onLoad();
      img.src = this.template.replace("{z}", z).replace("{x}", x).replace("{y}", y);
      this.cache.set(key, img);
      if (this.cache.size > MAX_CACHE) this.cache.delete(this.cache.keys().next().value);
    }
    return img;
  }

  draw(ctx, view) {
    const mPerPx = 1 / view.scale;
    const z = Math.max(0, Math.min(19, Math.round(Math.log2((156543.03 * Math.cos((this.lat0 * Math.PI) / 180)) / mPerPx))));
    const [nTop, eLeft] = view.toMission(0, 0);
    const [nBottom, eRight] = view.toMission(view.width, view.height);
    const [x0, y0] = TileLayer.tileXY(...this.latLon(nTop, eLeft), z);
    const [x1, y1] = TileLayer.tileXY(...this.latLon(nBottom, eRight), z);
    const k = 2 ** z;
    if ((Math.floor(x1) - Math.floor(x0) + 1) * (Math.floor(y1) - Math.floor(y0) + 1) > 100) return;
    for (let tx = Math.floor(x0); tx <= Math.floor(x1); tx += 1) {
      for (let ty = Math.max(0, Math.floor(y0)); ty <= Math.min(k - 1, Math.floor(y1)); ty += 1) {
        const img = this.image(z, ((tx % k) + k) % k, ty);
        if (!img.complete || !img.naturalWidth) continue;
        const [sx0, sy0] = view.toScreen(...this.ne(...TileLayer.tileLatLon(tx, ty, z)));
        const [sx1, sy1] = view.toScreen(...this.ne(...TileLayer.tileLatLon(tx + 1, ty + 1, z)));
        ctx.drawImage(img, sx0, sy0, sx1 - sx0, sy1 - sy0);
      }
    }
  }
}
