// evpr viewer: helpers shared by the query and results pages (plain JS, no dependencies).
"use strict";

const evpr = {
  key() {
    return sessionStorage.getItem("evpr-api-key") || "";
  },
  headers(extra) {
    const h = Object.assign({}, extra || {});
    const k = evpr.key();
    if (k) h.Authorization = "Bearer " + k;
    return h;
  },
  // fetch with the API key; throws an Error carrying the service's "detail" on non-2xx
  async fetch(url, opts) {
    opts = Object.assign({}, opts || {});
    opts.headers = evpr.headers(opts.headers);
    const resp = await fetch(url, opts);
    if (!resp.ok) {
      let detail = resp.statusText;
      try { detail = (await resp.json()).detail || detail; } catch (e) { /* not JSON */ }
      const err = new Error(`${resp.status}: ${detail}`);
      err.status = resp.status;
      throw err;
    }
    return resp;
  },
  bindKeyInput(input) {
    input.value = evpr.key();
    input.addEventListener("change", () => sessionStorage.setItem("evpr-api-key", input.value.trim()));
  },
  haversine(lat1, lon1, lat2, lon2) {
    const r = 6371008.8, rad = Math.PI / 180;
    const dp = (lat2 - lat1) * rad, dl = (lon2 - lon1) * rad;
    const a = Math.sin(dp / 2) ** 2 + Math.cos(lat1 * rad) * Math.cos(lat2 * rad) * Math.sin(dl / 2) ** 2;
    return 2 * r * Math.asin(Math.sqrt(Math.min(1, a)));
  },
  el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  },
};
