// Browser test of the dashboard: starts `surgscene serve --demo`, opens /?session=demo in the
// system's headless Chromium (driven by playwright-core, no downloaded browser), waits until a
// frame, a caption and graph edges are shown and update, checks the numbers on the page against
// /metrics, kills and restarts the server to see the page reconnect, and saves a screenshot.
//
//   node dashboard.test.mjs [SURGSCENE_BIN]
//
// Environment: SURGSCENE_BIN (default $CARGO_TARGET_DIR/debug/surgscene or target/debug/surgscene),
// SURGSCENE_WEIGHTS (default: the repository's weights/), CHROMIUM (default /usr/bin/chromium),
// SCREENSHOT (default docs/img/dashboard.png), REQUIRE_SESSION_REPORT=1 to make the session
// report page (GET /v1/sessions/demo/report?format=html) mandatory instead of checked-if-present.

import { spawn } from 'node:child_process';
import { mkdtempSync, mkdirSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { dirname, join, resolve } from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';

const ROOT = resolve(dirname(fileURLToPath(import.meta.url)), '../..');
const BIN = process.argv[2] || process.env.SURGSCENE_BIN || join(process.env.CARGO_TARGET_DIR || join(ROOT, 'target'), 'debug/surgscene');
const WEIGHTS = process.env.SURGSCENE_WEIGHTS || join(ROOT, 'weights');
const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';
const SCREENSHOT = resolve(ROOT, process.env.SCREENSHOT || 'docs/img/dashboard.png');
const REQUIRE_REPORT = process.env.REQUIRE_SESSION_REPORT === '1';
const WAIT_MS = 90_000; // a debug build of the default model on 2 busy cores: ~2 reports/s
// The demo's send rate (client::demo::NATURAL_FPS).
const DEMO_FPS = 10;
const INTERACTIONS = ['Idle', 'Grasping', 'Retraction', 'Tissue Manipulation', 'Tool Manipulation', 'Cutting', 'Cauterization',
  'Suction', 'Looping', 'Suturing', 'Clipping', 'Staple', 'Ultrasound Sensing'];

const results = [];
function check(name, ok, detail = '') {
  results.push({ name, ok });
  console.log(`${ok ? 'ok' : 'not ok'} - ${name}${detail ? ` (${detail})` : ''}`);
  return ok;
}
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

const servers = new Set();
process.on('exit', () => { for (const p of servers) if (p.exitCode === null) p.kill('SIGKILL'); });

/** Start `serve --demo`; resolves with the process and its base URL once /readyz answers 200. */
async function startServer(addr = '127.0.0.1:0') {
  const proc = spawn(BIN, ['serve', '--demo', '--weights', WEIGHTS, '--addr', addr], {
    stdio: ['ignore', 'pipe', 'pipe'],
    env: { ...process.env, RUST_LOG: process.env.RUST_LOG || 'warn' },
  });
  servers.add(proc);
  let stderr = '';
  proc.stderr.on('data', (d) => { stderr = (stderr + d).slice(-4000); });
  const base = await new Promise((ok, fail) => {
    let out = '';
    const timer = setTimeout(() => fail(new Error(`server did not start in 60 s; stderr: ${stderr}`)), 60_000);
    proc.stdout.on('data', (d) => {
      out += d;
      const m = /serving on (http:\/\/[^\s]+)/.exec(out);
      if (m) { clearTimeout(timer); ok(m[1]); }
    });
    proc.on('exit', (code) => { clearTimeout(timer); fail(new Error(`server exited with ${code}; stderr: ${stderr}`)); });
  });
  for (let i = 0; i < 120; i++) {
    try { if ((await fetch(base + '/readyz')).ok) break; } catch { /* not yet */ }
    await sleep(250);
  }
  return { proc, base };
}

function stopServer(proc) {
  return new Promise((ok) => {
    if (proc.exitCode !== null) return ok();
    proc.once('exit', () => ok());
    proc.kill('SIGTERM');
    setTimeout(() => proc.kill('SIGKILL'), 15_000);
  });
}

/** Prometheus text → { counters, histograms } for the series the test compares. */
async function metrics(base) {
  const text = await (await fetch(base + '/metrics')).text();
  const m = { ok: 0, error: 0, dropped: 0, totalBuckets: [], at: performance.now() };
  for (const line of text.split('\n')) {
    let r;
    if ((r = /^surgscene_frames_processed_total\{result="(\w+)"\} (\S+)/.exec(line))) m[r[1]] = Number(r[2]);
    else if ((r = /^surgscene_frames_dropped_total\{reason="\w+"\} (\S+)/.exec(line))) m.dropped += Number(r[1]);
    else if ((r = /^surgscene_stage_ms_bucket\{stage="total",le="([^"]+)"\} (\S+)/.exec(line))) {
      m.totalBuckets.push([r[1] === '+Inf' ? Infinity : Number(r[1]), Number(r[2])]);
    }
  }
  return m;
}

/** The bucket bounds [lo, hi] holding quantile q of the frames counted between two snapshots. */
function bucketOfQuantile(m0, m1, q) {
  const before = new Map(m0.totalBuckets.map(([le, n]) => [le, n]));
  const delta = m1.totalBuckets.map(([le, n]) => [le, n - (before.get(le) || 0)]);
  const total = delta.length ? delta[delta.length - 1][1] : 0;
  if (!total) return null;
  let lo = 0;
  for (const [le, n] of delta) {
    if (n >= q * total) return { lo, hi: le, count: total };
    lo = le;
  }
  return null;
}

/** The numbers as shown on the page (the DOM, not the script's state). */
async function shown(page) {
  return page.evaluate(() => {
    const num = (id) => { const v = document.getElementById(id).dataset.value; return v === '' ? null : Number(v); };
    return {
      fpsIn: num('fps-in'), fpsOut: num('fps-out'), p50: num('lat-p50'), p95: num('lat-p95'),
      dropped: num('dropped'), received: num('received'),
      seq: Number(document.getElementById('caption').dataset.seq),
      conn: document.getElementById('conn').dataset.state,
      sinceReportMs: performance.now() - window.surgsceneLastReportSeen,
    };
  });
}

/** Poll `fn(arg)` in the page (page.evaluate, so the page's CSP needs no 'unsafe-eval'). */
async function waitFor(page, what, fn, arg) {
  const end = performance.now() + WAIT_MS;
  let last;
  while (performance.now() < end) {
    try {
      if (await page.evaluate(fn, arg)) return true;
    } catch (e) {
      last = e.message.split('\n')[0];
    }
    await sleep(100);
  }
  return check(what, false, `not within ${WAIT_MS / 1000} s${last ? ': ' + last : ''}`);
}

async function main() {
  const t0 = performance.now();
  let server = await startServer();
  const base = server.base;
  const port = new URL(base).port;
  const profile = mkdtempSync(join(tmpdir(), 'surgscene-chromium-'));
  const context = await chromium.launchPersistentContext(profile, {
    executablePath: CHROMIUM,
    headless: true,
    viewport: { width: 1440, height: 900 },
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run', '--disable-background-networking',
      '--disable-component-update', '--disable-sync'],
  });
  const jsErrors = [];
  try {
    const page = context.pages()[0] || await context.newPage();
    page.on('pageerror', (e) => jsErrors.push(String(e)));
    // Console errors count, except the 404s of the session-store routes a server without them
    // answers, and failed socket attempts while the server is down on purpose.
    let restarting = false;
    page.on('console', (m) => {
      if (m.type() !== 'error') return;
      const url = m.location().url || '';
      if (/404/.test(m.text()) && new URL(url || base).pathname.startsWith('/v1/sessions')) return;
      if (restarting && /WebSocket/.test(m.text())) return;
      jsErrors.push(`${m.text()} ${url}`);
    });
    // Every request the page makes must go to this server (an OR network is closed).
    const foreign = [];
    page.on('request', (r) => { if (!r.url().startsWith(base) && !r.url().startsWith('ws://127.0.0.1:' + port) && !r.url().startsWith('data:')) foreign.push(r.url()); });
    await page.addInitScript(() => {
      // Notes when the page last showed a report, for the /metrics tolerance below.
      window.surgsceneLastReportSeen = performance.now();
      new MutationObserver(() => { window.surgsceneLastReportSeen = performance.now(); })
        .observe(document, { subtree: true, attributes: true, attributeFilter: ['data-seq'] });
      window.__test = {
        // A hash of sampled canvas pixels, or null while nothing (or only black) is drawn.
        canvasSig() {
          const c = document.getElementById('frame');
          if (!c || document.getElementById('stage-empty').hidden === false) return null;
          const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
          let h = 0, lit = 0;
          for (let i = 0; i < d.length; i += 397) { h = (h * 31 + d[i]) >>> 0; if (d[i] > 16) lit++; }
          return lit > 10 ? h : null;
        },
        edgeText: () => [...document.querySelectorAll('#graph .edge-label')].map((g) => g.textContent).join('|'),
      };
    });
    const m0 = await metrics(base);
    const html = await page.goto(base + '/?session=demo');
    check('GET / serves the page as text/html', html.status() === 200 && /^text\/html/.test(html.headers()['content-type'] || ''));

    // A frame is drawn (non-blank canvas) and changes.
    if (await waitFor(page, 'a frame is shown', () => window.__test.canvasSig() !== null)) {
      const first = await page.evaluate(() => window.__test.canvasSig());
      check('a frame is shown', true);
      if (await waitFor(page, 'the frame updates', (f) => { const s = window.__test.canvasSig(); return s !== null && s !== f; }, first)) {
        check('the frame updates', true);
      }
    }
    // A caption is shown and updates (new report, maybe the same sentence).
    if (await waitFor(page, 'a caption is shown', () => {
      const c = document.getElementById('caption');
      return c.textContent.trim().length > 3 && c.textContent !== '—' && c.dataset.seq !== '';
    })) {
      const c1 = await page.$eval('#caption', (c) => ({ text: c.textContent, seq: Number(c.dataset.seq) }));
      check('a caption is shown', /[a-z]/.test(c1.text), JSON.stringify(c1.text));
      if (await waitFor(page, 'the caption updates', (s) => Number(document.getElementById('caption').dataset.seq) > s, c1.seq)) {
        check('the caption updates', true);
      }
    }
    // Graph edges: labelled with an interaction and a confidence, and updating.
    if (await waitFor(page, 'graph edges are shown', () => document.querySelectorAll('#graph .edge').length > 0)) {
      const labels = await page.$$eval('#graph .edge-label', (gs) => gs.map((g) => g.textContent));
      const good = labels.every((l) => { const m = /^(.+) (0\.\d\d|1\.00)$/.exec(l.trim()); return m && INTERACTIONS.includes(m[1]); });
      check('graph edges are shown, labelled with an interaction and its confidence', labels.length > 0 && good, labels.join('; '));
      const e1 = await page.evaluate(() => window.__test.edgeText());
      if (await waitFor(page, 'the graph updates', (e) => window.__test.edgeText() !== e, e1)) {
        check('the graph updates', true);
      }
    }
    const badge = await page.$eval('#conn', (b) => b.dataset.state);
    check('connection badge says live', badge === 'live', badge);

    // Let the indicators fill their 5 s windows, sampling /metrics at the window's start.
    const mA = await metrics(base);
    await sleep(5500);
    const s = await shown(page);
    const m1 = await metrics(base);
    const answered = m1.ok + m1.error + m1.dropped;
    // Every frame up to the shown seq was answered before its report reached the page; after it,
    // at most the frames the demo sent since then (DEMO_FPS × (that report's latency + time since
    // it was shown), ×1.5 for pacing jitter) plus the 2 a stream holds in flight.
    const sentSince = Math.ceil(1.5 * DEMO_FPS * ((s.p95 || 1000) + s.sinceReportMs + (m1.at - mA.at - 5500)) / 1000) + 2;
    check('shown frame seq agrees with /metrics answered frames', answered >= s.seq + 1 && answered - (s.seq + 1) <= sentSince,
      `seq ${s.seq}, answered ${answered}, tolerance +${sentSince}`);
    check('reports received ≤ frames processed (/metrics) since the page opened', s.received >= 1 && s.received <= m1.ok - m0.ok,
      `page ${s.received}, metrics ${m1.ok - m0.ok}`);
    check('dropped shown ≤ frames dropped (/metrics) since the page opened', s.dropped !== null && s.dropped <= m1.dropped - m0.dropped,
      `page ${s.dropped}, metrics ${m1.dropped - m0.dropped}`);
    // The histogram's buckets are 2–2.5× apart; the page's p50 is over its last ≤100 reports,
    // all inside the metrics window: it must fall in the bucket of the window's median or a neighbour.
    const bq = bucketOfQuantile(m0, m1, 0.5);
    const bounds = [0, ...m1.totalBuckets.map(([le]) => le)];
    const lo = bq ? bounds[Math.max(0, bounds.indexOf(bq.lo) - 1)] : 0;
    const hi = bq ? bounds[Math.min(bounds.length - 1, bounds.indexOf(bq.hi) + 1)] : 0;
    check('latency p50 agrees with the /metrics total-latency histogram', bq !== null && s.p50 !== null && s.p50 >= lo && s.p50 <= hi,
      `page p50 ${s.p50?.toFixed(0)} ms, metrics median bucket (${bq?.lo}, ${bq?.hi}], accepted [${lo}, ${hi}]`);
    check('latency p95 ≥ p50', s.p95 !== null && s.p95 >= s.p50, `${s.p95?.toFixed(0)} ≥ ${s.p50?.toFixed(0)}`);
    // Rates over the same ~5 s: reports/s vs processed/s, input fps vs answered frames/s.
    const dt = (m1.at - mA.at) / 1000;
    const okRate = (m1.ok - mA.ok) / dt;
    const inRate = (answered - (mA.ok + mA.error + mA.dropped)) / dt;
    // Both are 5 s windows of counts of a few to a few dozen events; the page's input window is
    // shifted back by the end-to-end latency (~1 s) and the demo's send rate varies while its
    // first loop renders (rendering competes with the model for 2 cores): 35 % for output,
    // 50 % for input, and never above the demo's rate. Counting the wrong thing (reports as
    // input, ms as s, seq gaps twice) is off by far more.
    const near = (a, b, tol) => a !== null && Math.abs(a - b) <= Math.max(0.6, tol * b);
    check('output fps agrees with /metrics processed rate', near(s.fpsOut, okRate, 0.35), `page ${s.fpsOut?.toFixed(2)}, metrics ${okRate.toFixed(2)}`);
    check('input fps agrees with /metrics answered rate', near(s.fpsIn, inRate, 0.5) && s.fpsIn <= 1.15 * DEMO_FPS,
      `page ${s.fpsIn?.toFixed(2)}, metrics ${inRate.toFixed(2)}, demo ${DEMO_FPS}`);

    mkdirSync(dirname(SCREENSHOT), { recursive: true });
    await page.screenshot({ path: SCREENSHOT });
    check('screenshot saved', true, SCREENSHOT);

    // The session report page of the session store, when this server has it.
    const report = await fetch(`${base}/v1/sessions/demo/report?format=html`);
    if (report.status === 200) {
      const rp = await context.newPage();
      const r = await rp.goto(`${base}/v1/sessions/demo/report?format=html`);
      const body = await rp.textContent('body');
      check('session report page opens', r.status() === 200 && /demo/.test(body || ''), `${(body || '').length} characters`);
      const link = await page.$eval('#report-link', (a) => !a.hidden);
      check('dashboard links the session report', link);
      await rp.close();
    } else if (REQUIRE_REPORT) {
      check('session report page opens', false, `GET /v1/sessions/demo/report?format=html answered ${report.status}`);
    } else {
      console.log(`skip - session report page (answers ${report.status}; REQUIRE_SESSION_REPORT=1 makes it mandatory)`);
    }

    // Reconnect: stop the server, see the badge say so, start it again on the same port.
    restarting = true;
    await stopServer(server.proc);
    const down = await waitFor(page, 'the page notices the server is gone', () => ['reconnecting', 'connecting'].includes(document.getElementById('conn').dataset.state));
    if (down) check('the page notices the server is gone', true);
    server = await startServer('127.0.0.1:' + port);
    if (await waitFor(page, 'the page reconnects and shows frames again', () => document.getElementById('conn').dataset.state === 'live'
      && Number(document.getElementById('received').dataset.value) > 0)) {
      check('the page reconnects and shows frames again', true);
    }
    check('no request leaves the server', foreign.length === 0, foreign.slice(0, 3).join(', '));
    check('no JavaScript errors', jsErrors.length === 0, jsErrors.slice(0, 3).join(' | '));
  } finally {
    await context.close().catch(() => {});
    await stopServer(server.proc);
    rmSync(profile, { recursive: true, force: true });
  }
  const failed = results.filter((r) => !r.ok).length;
  console.log(`browser test took ${((performance.now() - t0) / 1000).toFixed(1)} s`);
  console.log(`${results.length - failed} passed, ${failed} failed`);
  process.exit(failed ? 1 : 0);
}

main().catch((e) => {
  console.log(`not ok - browser test crashed: ${e.stack || e}`);
  const failed = results.filter((r) => !r.ok).length + 1;
  console.log(`${results.length - failed + 1} passed, ${failed} failed`);
  process.exit(1);
});
