// dvlbridge status page: polls /status.json once a second and draws it (no external assets).
"use strict";

const SVG_NS = "http://www.w3.org/2000/svg";
const WIDTH = 720, HEIGHT = 220, MARGIN = 36;
const SERIES = [["north", "#1f5fbf"], ["east", "#2a8a3a"], ["down", "#8a2a8a"], ["sigma", "#999"]];

function text(id, value) {
  document.getElementById(id).textContent = value === null || value === undefined ? "-" : String(value);
}

function element(name, attrs, content) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, value);
  if (content !== undefined) node.textContent = content;
  return node;
}

function drawBeams(beams) {
  const box = document.getElementById("beams");
  box.replaceChildren(...beams.map((state, i) => {
    const span = document.createElement("span");
    span.className = state;
    span.id = "beam-" + (i + 1);
    span.textContent = "beam " + (i + 1) + ": " + state;
    return span;
  }));
}

function drawPlot(history) {
  const svg = document.getElementById("plot");
  svg.replaceChildren();
  const t = history.t;
  const values = SERIES.flatMap(([name]) => history[name].filter((v) => v !== null));
  if (t.length === 0 || values.length === 0) {
    svg.appendChild(element("text", { x: MARGIN, y: HEIGHT / 2 }, "no velocity yet"));
    return;
  }
  const t0 = Math.min(...t), t1 = Math.max(0, ...t);
  let lo = Math.min(0, ...values), hi = Math.max(0, ...values);
  if (hi - lo < 1e-3) { hi += 5e-4; lo -= 5e-4; }
  const x = (v) => MARGIN + (WIDTH - 2 * MARGIN) * (t1 > t0 ? (v - t0) / (t1 - t0) : 1);
  const y = (v) => HEIGHT - MARGIN - (HEIGHT - 2 * MARGIN) * (v - lo) / (hi - lo);
  svg.appendChild(element("line", { x1: MARGIN, x2: WIDTH - MARGIN, y1: y(0), y2: y(0), stroke: "#ccc" }));
  svg.appendChild(element("text", { x: 2, y: y(hi) + 4 }, hi.toFixed(3)));
  svg.appendChild(element("text", { x: 2, y: y(lo) + 4 }, lo.toFixed(3)));
  svg.appendChild(element("text", { x: MARGIN, y: HEIGHT - 8 }, t0.toFixed(0) + " s"));
  svg.appendChild(element("text", { x: WIDTH - MARGIN - 10, y: HEIGHT - 8 }, "now"));
  for (const [name, colour] of SERIES) {
    const points = [];
    history[name].forEach((v, i) => { if (v !== null) points.push(x(t[i]).toFixed(1) + "," + y(v).toFixed(1)); });
    svg.appendChild(element("polyline", { id: "line-" + name, points: points.join(" "), fill: "none", stroke: colour }));
  }
  text("span", Math.round(t1 - t0));
}

function drawTable(id, rows) {
  const table = document.getElementById(id);
  table.replaceChildren(...rows.map((cells) => {
    const tr = document.createElement("tr");
    for (const [value, cls] of cells) {
      const td = document.createElement("td");
      td.textContent = value === null || value === undefined ? "-" : String(value);
      if (cls) td.className = cls;
      tr.appendChild(td);
    }
    return tr;
  }));
}

function flatten(stats) {
  return Object.entries(stats).map(([key, value]) =>
    [[key], [typeof value === "object" && value !== null ? JSON.stringify(value) : value]]);
}

function draw(status) {
  drawBeams(status.beams);
  text("stage", status.stage);
  text("stage-code", status.stage_code);
  text("range", status.range_m === null ? null : status.range_m.toFixed(2));
  text("reason", status.reason ? "no velocity: " + status.reason : "");
  drawPlot(status.history);
  drawTable("stats", flatten(status.stats));
  const ap = status.autopilot;
  const parts = [];
  if (ap.autopilot) parts.push(ap.autopilot + " (system " + ap.system + ")");
  if (ap.check) parts.push("parameter check: " + ap.check);
  if (ap.origin) parts.push("origin: " + ap.origin);
  if (ap.timesync) parts.push("time sync: " + ap.timesync);
  text("autopilot-summary", parts.length ? parts.join("; ") : "not heard yet");
  drawTable("params", (ap.params || []).map((p) =>
    [[p.name], [p.value], ["needs " + p.needed], [p.status, p.status]]));
}

async function refresh() {
  try {
    const response = await fetch("/status.json", { cache: "no-store" });
    draw(await response.json());
    text("error", "");
  } catch (err) {
    text("error", "status unavailable: " + err);
  }
}

refresh();
setInterval(refresh, 1000);
