// The demo page in headless Chromium (Playwright driving Debian's chromium; SwiftShader WebGPU):
// it must stream the demo policy tick for tick as the native CPU twins do (`flashvla run
// --backend cpu --json`, same seed), show the plot after N ticks (checked on a screenshot), and
// show a bad checkpoint's error in the page.
//
// usage: node web/tests/page.cjs --expected cpu.jsonl [--native gpu.jsonl] --ticks N --seed S
//        (run from the repository root after web/build.sh; NODE_PATH must reach playwright-core
//        and pngjs, which .ci/run installs)
"use strict";
const fs = require("fs");
const http = require("http");
const path = require("path");
const { chromium } = require("playwright-core");
const { PNG } = require("pngjs");

const args = Object.fromEntries(
  process.argv.slice(2).reduce((acc, a, i, all) => (a.startsWith("--") ? [...acc, [a.slice(2), all[i + 1]]] : acc), []),
);
const ticks = Number(args.ticks ?? 12);
const seed = Number(args.seed ?? 0);
const root = process.cwd();
const out = path.join(root, "target", "web");
fs.mkdirSync(out, { recursive: true });

// The native run's per-tick lines (the last line is its summary).
function readRun(file) {
  return fs.readFileSync(file, "utf8").trim().split("\n").map((l) => JSON.parse(l)).filter((o) => "tick" in o);
}

const TYPES = { ".html": "text/html", ".js": "text/javascript", ".wasm": "application/wasm",
                ".json": "application/json" };

// A static server over the repository root on 127.0.0.1 (WebGPU needs a secure context).
function serve() {
  const server = http.createServer((req, res) => {
    const p = path.normalize(decodeURIComponent(new URL(req.url, "http://x").pathname));
    const file = path.join(root, p);
    if (!file.startsWith(root) || !fs.existsSync(file) || fs.statSync(file).isDirectory()) {
      res.writeHead(404);
      res.end("not found");
      return;
    }
    res.writeHead(200, { "content-type": TYPES[path.extname(file)] ?? "application/octet-stream" });
    fs.createReadStream(file).pipe(res);
  });
  return new Promise((resolve) => server.listen(0, "127.0.0.1", () => resolve(server)));
}

function fail(msg) {
  console.error(`page test FAILED: ${msg}`);
  process.exitCode = 1;
  throw new Error(msg);
}

function close(got, want, atol, rtol) {
  let worst = 0;
  for (let i = 0; i < want.length; i++) {
    const d = Math.abs(got[i] - want[i]);
    if (!(d <= atol + rtol * Math.abs(want[i]))) return { ok: false, at: i, got: got[i], want: want[i] };
    worst = Math.max(worst, d);
  }
  return { ok: got.length === want.length, worst };
}

function hexRgb(h) {
  return [1, 3, 5].map((i) => parseInt(h.slice(i, i + 2), 16));
}

async function run(page, port, query) {
  await page.goto(`http://127.0.0.1:${port}/web/index.html?${query}`);
  await page.waitForFunction(() => window.flashvla && window.flashvla.done, null, { timeout: 300000 });
  return page.evaluate(() => window.flashvla);
}

async function main() {
  const expected = readRun(args.expected);
  const server = await serve();
  const port = server.address().port;
  const browser = await chromium.launch({
    executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
    args: ["--no-sandbox", "--enable-unsafe-webgpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run"],
  });
  try {
    const page = await browser.newPage({ viewport: { width: 1000, height: 560 } });
    const logs = [];
    page.on("console", (m) => logs.push(m.text()));

    // 1. The stream, tick for tick against the native CPU twins.
    const s = await run(page, port, `ticks=${ticks}&seed=${seed}`);
    if (s.error) fail(`the page reported an error: ${s.error}\n${logs.join("\n")}`);
    if (s.ticks.length !== ticks) fail(`${s.ticks.length} ticks, expected ${ticks}`);
    if (expected.length !== ticks) fail(`the native run has ${expected.length} ticks, expected ${ticks}`);
    let worst = 0;
    for (let k = 0; k < ticks; k++) {
      const [b, n] = [s.ticks[k], expected[k]];
      if (b.phase !== n.phase) fail(`tick ${k}: page ${b.phase}, native ${n.phase}`);
      // The native GPU path's tolerance against the CPU twins (tests/stream.rs).
      const c = close(b.actions.flat(), n.actions.flat(), 1e-4, 1e-4);
      if (!c.ok) fail(`tick ${k}: action ${c.at}: page ${c.got}, native CPU twins ${c.want}`);
      worst = Math.max(worst, c.worst);
    }
    console.log(`page == native CPU twins over ${ticks} ticks (seed ${seed}); worst difference ${worst.toExponential(2)}`);
    console.log(`adapter: ${s.adapter}`);

    // 2. The plot, on a screenshot: every action dimension's colour is drawn inside the canvas.
    const shot = path.join(out, "page.png");
    await page.screenshot({ path: shot });
    const png = PNG.sync.read(fs.readFileSync(shot));
    const box = await page.locator("#plot").boundingBox();
    const dim = expected[0].actions[0].length;
    const colors = await page.evaluate(() => Array.from(document.querySelectorAll("#legend span")).map((e) => e.style.color));
    if (colors.length !== dim) fail(`the legend shows ${colors.length} dimensions, expected ${dim}`);
    const want = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                  "#7f7f7f", "#bcbd22", "#17becf"].slice(0, dim).map(hexRgb);
    const counts = want.map(() => 0);
    for (let y = Math.ceil(box.y); y < box.y + box.height; y++) {
      for (let x = Math.ceil(box.x); x < box.x + box.width; x++) {
        const i = (y * png.width + x) * 4;
        want.forEach(([r, g, b], d) => {
          if (Math.abs(png.data[i] - r) + Math.abs(png.data[i + 1] - g) + Math.abs(png.data[i + 2] - b) < 24) counts[d]++;
        });
      }
    }
    const missing = counts.map((n, d) => [n, d]).filter(([n]) => n < 40);
    if (missing.length) fail(`the plot lacks action dims ${missing.map(([, d]) => d).join(", ")} (pixels: ${counts})`);
    console.log(`plot: pixels per action dimension ${counts.join(" ")} (${shot})`);

    // 3. A bad checkpoint: its error is shown in the page.
    const bad = path.join(out, "bad");
    fs.mkdirSync(bad, { recursive: true });
    fs.copyFileSync(path.join(root, "weights/demo/config.json"), path.join(bad, "config.json"));
    const w = fs.readFileSync(path.join(root, "weights/demo/model.safetensors"));
    fs.writeFileSync(path.join(bad, "model.safetensors"), w.subarray(0, w.length >> 1));
    const e = await run(page, port, "ticks=4&model=../target/web/bad");
    const shown = await page.locator("#error").innerText();
    const visible = await page.locator("#error").isVisible();
    if (!e.error || !visible || !shown.includes("truncated")) fail(`bad checkpoint: page shows ${JSON.stringify(shown)} (visible ${visible})`);
    console.log(`bad checkpoint: the page shows "${shown}"`);

    // 4. Tick latency, the page (SwiftShader) beside the native run given with --native.
    const p50 = (xs) => [...xs].sort((a, b) => a - b)[Math.floor(xs.length / 2)];
    const browserMs = p50(s.latencyMs.slice(1));
    let line = `tick latency p50 (observe + step, first tick left out): headless Chromium ${browserMs.toFixed(2)} ms`;
    if (args.native) {
      const native = readRun(args.native).map((t) => t.latency_ms);
      line += `; native ${p50(native.slice(1)).toFixed(2)} ms`;
    }
    console.log(line);
  } finally {
    await browser.close();
    server.close();
  }
}

main().catch((e) => {
  if (!process.exitCode) console.error(e);
  process.exitCode = 1;
});
