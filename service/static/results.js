// evpr viewer, results page: Recall@N curves per scenario and the table, from /results.json
// (the results.json `evpr evaluate` writes; format evpr-evaluation/1).
"use strict";

const COLORS = ["#2b6cb0", "#c81e1e", "#1a8f3a", "#b7791f", "#6b46c1", "#319795"];

function curve(scenario, methods, ns, chance) {
  const W = 300, H = 220, L = 36, B = 28, T = 22, R = 8;
  const c = evpr.el("canvas", { width: W, height: H, "data-scenario": scenario });
  const ctx = c.getContext("2d");
  const nMax = Math.max(...ns);
  const x = (n) => L + ((n - 1) / Math.max(1, nMax - 1)) * (W - L - R);
  const y = (r) => H - B - r * (H - B - T);
  ctx.font = "12px sans-serif";
  ctx.fillStyle = "#1d1d1d";
  ctx.fillText(scenario, L, 14);
  ctx.strokeStyle = "#ccc";
  for (const r of [0, 0.25, 0.5, 0.75, 1]) {
    ctx.beginPath(); ctx.moveTo(L, y(r)); ctx.lineTo(W - R, y(r)); ctx.stroke();
    ctx.fillText(r.toFixed(2), 2, y(r) + 4);
  }
  for (const n of ns) ctx.fillText(String(n), x(n) - 6, H - 10);
  const line = (vals, color, dash) => {
    ctx.strokeStyle = color; ctx.setLineDash(dash || []); ctx.lineWidth = 2;
    ctx.beginPath();
    ns.forEach((n, i) => { const v = vals[String(n)]; if (v === undefined) return; i ? ctx.lineTo(x(n), y(v)) : ctx.moveTo(x(n), y(v)); });
    ctx.stroke(); ctx.setLineDash([]);
  };
  methods.forEach(([, m], i) => {
    const s = (m.scenarios || {})[scenario];
    if (s) line(s.recall, COLORS[i % COLORS.length]);
  });
  if (chance) line(chance, "#999", [4, 3]);
  return c;
}

// the `confidence` block of results.json (docs/confidence.md): one row per method and scenario
function confidenceTable(block) {
  const table = document.getElementById("confidence");
  if (!block || !block.methods) {
    table.replaceChildren(evpr.el("tr", {}, evpr.el("td", {}, (block && block.why) || "no confidence block")));
    return;
  }
  const cols = ["PR-AUC", "R@P99", "R@P100", "ECE", "Brier", "AUROC (+off-map)", "off-map fixes (wrong)"];
  const head = evpr.el("tr");
  for (const c of ["method", "scenario", "queries", ...cols]) head.append(evpr.el("th", {}, c));
  table.append(head);
  const f = (v) => (v === null || v === undefined || Number.isNaN(v) ? "-" : v.toFixed(3));
  for (const [name, m] of Object.entries(block.methods)) {
    for (const [sc, r] of Object.entries(m.scenarios || {})) {
      const tr = evpr.el("tr", { "data-method": name });
      const off = r.off_map || {};
      for (const v of [name, sc, String(r.queries), f(r.pr_auc), f(r.recall_at_p99), f(r.recall_at_p100),
        f(r.ece), f(r.brier), f(r.auroc_with_off_map), `${off.fixes}/${off.queries} (${off.false_fixes})`]) {
        tr.append(evpr.el("td", {}, v));
      }
      table.append(tr);
    }
  }
}

async function init() {
  evpr.bindKeyInput(document.getElementById("api-key"));
  const status = document.getElementById("status");
  try {
    const d = await (await evpr.fetch("/results.json")).json();
    const methods = Object.entries(d.methods || {});
    const ns = (d.protocol && d.protocol.ns) || [1, 5, 10];
    const scenarios = (d.protocol && d.protocol.scenarios) ||
      Object.keys((methods[0] && methods[0][1].scenarios) || {});
    const chance = (d.chance && d.chance.scenarios) || {};
    const box = document.getElementById("curves");
    const legend = evpr.el("p", { class: "legend" });
    methods.forEach(([, m], i) => {
      const dot = evpr.el("span", { class: "dot" });
      dot.style.background = COLORS[i % COLORS.length];
      legend.append(dot, document.createTextNode(" " + (m.label || "") + " "));
    });
    legend.append(document.createTextNode(" (dashed: chance)"));
    box.append(legend);
    for (const sc of scenarios) box.append(curve(sc, methods, ns, chance[sc]));
    const table = document.getElementById("table");
    const head = evpr.el("tr");
    head.append(evpr.el("th", {}, "method"), evpr.el("th", {}, "scenario"));
    for (const n of ns) head.append(evpr.el("th", {}, `R@${n}`));
    head.append(evpr.el("th", {}, "queries"));
    table.append(head);
    for (const [, m] of methods) {
      for (const sc of scenarios) {
        const s = (m.scenarios || {})[sc];
        if (!s) continue;
        const tr = evpr.el("tr");
        tr.append(evpr.el("td", {}, m.label || ""), evpr.el("td", {}, sc));
        for (const n of ns) {
          const v = s.recall[String(n)];
          tr.append(evpr.el("td", {}, v === undefined ? "-" : v.toFixed(3)));
        }
        tr.append(evpr.el("td", {}, String(s.n_queries)));
        table.append(tr);
      }
    }
    confidenceTable(d.confidence);
    status.textContent = `${d.dataset ? d.dataset.name : ""}: ${methods.length} methods, ${scenarios.length} scenarios, database ${d.protocol ? d.protocol.database_size : "?"} images`;
    document.body.dataset.state = "result";
  } catch (e) {
    status.textContent = e.message;
    status.className = "error";
    document.body.dataset.state = "error";
  }
}

init();
