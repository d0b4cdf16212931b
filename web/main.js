// The demo page: loads a policy from fetched bytes, streams it on WebGPU and plots the popped
// actions live. Everything it measured is also in `window.flashvla`, which the page test reads.
import init, { WebGpu, WebPolicy } from "./pkg/flashvla_web.js";

const params = new URLSearchParams(location.search);
const ticks = Number(params.get("ticks") ?? 60);
const seed = Number(params.get("seed") ?? 0);
const model = params.get("model") ?? "../weights/demo";

// One colour per action dimension (the plot test looks for them).
const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                "#7f7f7f", "#bcbd22", "#17becf"];

const state = { done: false, error: null, adapter: null, ticks: [], latencyMs: [] };
window.flashvla = state;

const $ = (id) => document.getElementById(id);

function showError(message) {
  state.error = message;
  $("error").textContent = message;
  $("error").style.display = "block";
}

async function fetchBytes(url) {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return new Uint8Array(await r.arrayBuffer());
}

// The executed trajectory: every popped chunk's rows, appended.
const trajectory = [];

function draw(dim) {
  const c = $("plot");
  const g = c.getContext("2d");
  g.fillStyle = "#ffffff";
  g.fillRect(0, 0, c.width, c.height);
  g.strokeStyle = "#e4e8ec";
  g.lineWidth = 1;
  g.beginPath();
  g.moveTo(0, c.height / 2);
  g.lineTo(c.width, c.height / 2);
  g.stroke();
  if (trajectory.length < 2) return;
  let lo = Infinity, hi = -Infinity;
  for (const row of trajectory) for (const v of row) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  const span = Math.max(hi - lo, 1e-6);
  const x = (i) => 8 + (i / (trajectory.length - 1)) * (c.width - 16);
  const y = (v) => c.height - 8 - ((v - lo) / span) * (c.height - 16);
  g.lineWidth = 2;
  for (let d = 0; d < dim; d++) {
    g.strokeStyle = COLORS[d % COLORS.length];
    g.beginPath();
    trajectory.forEach((row, i) => (i ? g.lineTo(x(i), y(row[d])) : g.moveTo(x(i), y(row[d]))));
    g.stroke();
  }
}

async function main() {
  await init();
  const gpu = await WebGpu.open();
  state.adapter = gpu.describe();
  $("adapter").textContent = `adapter: ${state.adapter}; shader-f16 ${gpu.shaderF16}, subgroups ${gpu.subgroups}`;
  const [config, weights] = await Promise.all([
    fetch(`${model}/config.json`).then((r) => {
      if (!r.ok) throw new Error(`${model}/config.json: HTTP ${r.status}`);
      return r.text();
    }),
    fetchBytes(`${model}/model.safetensors`),
  ]);
  const policy = WebPolicy.loadOnGpu(gpu, config, weights);
  const dim = policy.actionDim;
  $("legend").innerHTML = Array.from({ length: dim }, (_, d) =>
    `<span style="color:${COLORS[d % COLORS.length]}">■ a${d}</span>`).join("");
  const stream = policy.streamer(seed);
  let chunks = 0;
  for (let tick = 0; tick < ticks; tick++) {
    // As `flashvla run` does: a fresh synthetic observation every tick, then one step.
    const t0 = performance.now();
    stream.observeSynthetic(tick);
    const step = await stream.step();
    const ms = performance.now() - t0;
    const actions = Array.from(step.actions);
    const rows = [];
    for (let r = 0; r < actions.length / dim; r++) rows.push(actions.slice(r * dim, (r + 1) * dim));
    state.ticks.push({ tick, phase: step.isChunk ? "steady" : "cold", actions: rows, latency_ms: ms });
    state.latencyMs.push(ms);
    if (step.isChunk) {
      chunks++;
      trajectory.push(...rows);
    }
    const sorted = [...state.latencyMs].sort((a, b) => a - b);
    $("tick").textContent = tick;
    $("phase").textContent = step.isChunk ? "chunk" : "cold start";
    $("latency").textContent = ms.toFixed(2);
    $("p50").textContent = sorted[Math.floor(sorted.length / 2)].toFixed(2);
    $("chunks").textContent = chunks;
    draw(dim);
    // Let the page paint between ticks.
    await new Promise((r) => requestAnimationFrame(r));
  }
}

main()
  .catch((e) => showError(e instanceof Error ? e.message : String(e)))
  .finally(() => { state.done = true; });
