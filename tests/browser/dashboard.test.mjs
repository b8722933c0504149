// The dashboard in a real browser: Debian's headless Chromium driven by
// playwright-core, against the real `sweep serve` binary on 127.0.0.1:0.
// Screenshots of every page go to target/browser-artifacts/.
//
// Run by ./scripts/test; alone: (cd tests/browser && npm ci && npm test),
// with SWEEP_BIN pointing at a built binary (default target/debug/sweep).

import { test, before, after } from 'node:test';
import assert from 'node:assert/strict';
import { spawn } from 'node:child_process';
import { mkdirSync, mkdtempSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join, resolve } from 'node:path';
import { createInterface } from 'node:readline';
import { chromium } from 'playwright-core';

const root = resolve(import.meta.dirname, '..', '..');
const bin = process.env.SWEEP_BIN ?? join(root, 'target', 'debug', 'sweep');
const chromiumPath = process.env.SWEEP_CHROMIUM ?? '/usr/bin/chromium';
const artifacts = join(root, 'target', 'browser-artifacts');
const XSS_NAME = '<script>alert(1)</script>';

let server, base, dir, browser;

function startServer() {
  dir = mkdtempSync(join(tmpdir(), 'sweep-browser-'));
  const child = spawn(bin, ['serve', '--db', join(dir, 'sweep.db'), '--http', '127.0.0.1:0', '--grpc', '127.0.0.1:0',
    '--workers', '2', '--log-format', 'json'], { stdio: ['ignore', 'ignore', 'pipe'] });
  return new Promise((ok, fail) => {
    const timer = setTimeout(() => fail(new Error('sweep serve did not start in 30 s')), 30000);
    child.on('error', fail);
    createInterface({ input: child.stderr }).on('line', line => {
      try {
        const v = JSON.parse(line);
        if (v.fields?.message === 'sweep serving') { clearTimeout(timer); ok([child, `http://${v.fields.http}`]); }
      } catch { /* not a log line */ }
    });
  });
}

async function api(path, body) {
  const r = await fetch(base + path, body === undefined ? {} : { method: 'POST', body, headers: { 'content-type': 'application/json' } });
  return [r.status, await r.json()];
}

async function waitFor(what, check, seconds = 120) {
  const end = Date.now() + seconds * 1000;
  for (;;) {
    const v = await check();
    if (v) return v;
    if (Date.now() > end) throw new Error(`timed out waiting for ${what}`);
    await new Promise(r => setTimeout(r, 200));
  }
}

async function submit(spec) {
  const [status, row] = await api('/v1/experiments', JSON.stringify(spec));
  assert.equal(status, 201, JSON.stringify(row));
  return row.id;
}

async function finished(id) {
  return waitFor(`${id} to finish`, async () => {
    const [, row] = await api(`/v1/experiments/${id}`);
    return ['succeeded', 'failed', 'cancelled'].includes(row.state) && row;
  });
}

/// A page that fails the test on a JS error, a dialog (alert = injected
/// script ran) or any request that leaves the sweep server.
async function openPage(options = {}) {
  const context = await browser.newContext(options);
  const page = await context.newPage();
  const problems = [];
  page.on('pageerror', e => problems.push(`page error: ${e.message}`));
  page.on('dialog', d => { problems.push(`dialog: ${d.message()}`); d.dismiss(); });
  page.on('request', r => { if (!r.url().startsWith(base) && !r.url().startsWith('data:')) problems.push(`external request: ${r.url()}`); });
  page.problems = problems;
  return page;
}

async function shot(page, name) {
  await page.screenshot({ path: join(artifacts, `${name}.png`), fullPage: true });
}

before(async () => {
  mkdirSync(artifacts, { recursive: true });
  [server, base] = await startServer();
  browser = await chromium.launch({
    executablePath: chromiumPath,
    args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run', '--disable-background-networking',
      '--disable-component-update', '--disable-sync'],
  });
});

after(async () => {
  await browser?.close();
  server?.kill('SIGKILL');
  if (dir) rmSync(dir, { recursive: true, force: true });
});

test('a finished experiment shows the API numbers, the name stays inert, the replay plays', async () => {
  const id = await submit({ name: XSS_NAME, map: 'thesis-3x3', runs: 2, evaluation_episodes: 100, optimizer: { max_updates: 60 } });
  assert.equal((await finished(id)).state, 'succeeded');
  const [, evaluation] = await api(`/v1/experiments/${id}/evaluation`);

  const list = await openPage();
  let transferred = 0;
  list.on('response', async r => { transferred += (await r.body().catch(() => Buffer.alloc(0))).length; });
  await list.goto(base + '/');
  await list.waitForSelector(`#row-${id}`);
  assert.equal(await list.textContent(`#row-${id} a`), XSS_NAME, 'the name shows as text');
  await shot(list, 'list');
  assert.ok(transferred < 200_000, `list page transferred ${transferred} bytes`);

  const page = await openPage();
  await page.goto(`${base}/experiments/${id}`);
  assert.equal(await page.textContent('h1'), XSS_NAME);
  const s = evaluation.summary;
  assert.equal(await page.textContent('#s'), s.mean_steps.toFixed(4));
  assert.equal(await page.textContent('#pct'), s.percent_from_optimal.toFixed(1));
  assert.equal(await page.textContent('#sigma'), s.std_steps.toFixed(2));
  assert.equal(await page.textContent('#bad'), String(s.bad_runs));
  assert.equal(await page.locator('#runs tr').count(), 1 + evaluation.runs.length);
  assert.ok(await page.locator('#curve-svg polygon.band').count() === 1, 'the curve has its band');

  // The replay: a policy episode loads, steps and plays to its end.
  await page.waitForFunction(() => /step 0 of \d+/.test(document.getElementById('replay-info').textContent));
  const total = Number((await page.textContent('#replay-info')).match(/of (\d+)/)[1]);
  assert.ok(total >= 1);
  await page.click('#replay-step');
  assert.match(await page.textContent('#replay-info'), /^step 1 of/);
  await page.click('#replay-play');
  await page.waitForFunction(n => document.getElementById('replay-info').textContent.startsWith(`step ${n} of`), total);
  assert.ok(await page.locator('#replay-svg rect').count() >= 9, 'the map is drawn');
  await shot(page, 'experiment-finished');
  await page.check('#replay-greedy');
  await page.click('#replay-new');
  await page.waitForFunction(() => /step 0 of/.test(document.getElementById('replay-info').textContent));
  await shot(page, 'replay-greedy');

  // Reading works without JavaScript: the tables are server-rendered.
  const nojs = await openPage({ javaScriptEnabled: false });
  await nojs.goto(`${base}/experiments/${id}`);
  assert.equal(await nojs.textContent('#s'), s.mean_steps.toFixed(4));
  await shot(nojs, 'experiment-no-javascript');

  for (const p of [list, page, nojs]) assert.deepEqual(p.problems, []);
});

test('a running experiment updates in place, and the cancel button stops it', async () => {
  const id = await submit({ name: 'long one', map: 'thesis-8x8', runs: 1, optimizer: { max_updates: 100000, gradient_tolerance: 0 } });
  const list = await openPage();
  await list.goto(base + '/');
  await list.evaluate(() => { window.notReloaded = true; });
  const page = await openPage();
  await page.goto(`${base}/experiments/${id}`);
  await page.evaluate(() => { window.notReloaded = true; });
  const first = Number(await page.textContent('#updates'));
  // Progress arrives over SSE; the page is not reloaded.
  await page.waitForFunction(n => Number(document.getElementById('updates').textContent) > n + 5, first, { timeout: 60000 });
  await page.waitForFunction(() => document.getElementById('state').textContent === 'running');
  assert.equal(await page.evaluate(() => window.notReloaded), true, 'the page reloaded');
  await page.waitForFunction(() => Number(document.getElementById('live').dataset.events) >= 3, null, { timeout: 30000 });
  await shot(page, 'experiment-running');
  // The list refreshes its table in place while anything runs.
  await list.waitForFunction(() => Number(document.getElementById('experiments').dataset.refreshes) >= 1, null, { timeout: 30000 });
  assert.equal(await list.evaluate(() => window.notReloaded), true, 'the list reloaded');
  assert.equal(await list.textContent(`#row-${id} td:nth-child(3)`), 'running');
  await shot(list, 'list-running');

  await page.click('#cancel');
  await page.waitForFunction(() => document.getElementById('state').textContent === 'cancelled', null, { timeout: 30000 });
  assert.equal((await finished(id)).state, 'cancelled');
  await shot(page, 'experiment-cancelled');
  for (const p of [list, page]) assert.deepEqual(p.problems, []);
});

test('a bad spec shows the field error next to the field; a good one lands on its page', async () => {
  const page = await openPage();
  await page.goto(base + '/submit');
  await page.fill('#fields-form input[name=agents]', '0');
  await page.click('#submit-fields');
  await page.waitForSelector('#error-agents');
  assert.match(await page.textContent('#error-agents'), /agents/);
  assert.equal(await page.inputValue('#fields-form input[name=agents]'), '0', 'the form keeps what was typed');
  await shot(page, 'submit-field-error');

  await page.fill('#json-form textarea', '{"map": "thesis-3x3", "beta": 2}');
  await page.click('#submit-json');
  await page.waitForSelector('#error-json');
  assert.match(await page.textContent('#error-json'), /beta/);
  await shot(page, 'submit-json-error');

  await page.fill('#json-form textarea', JSON.stringify({ name: XSS_NAME, map: 'thesis-3x3', runs: 1, optimizer: { max_updates: 5 } }));
  await page.click('#submit-json');
  await page.waitForURL(/\/experiments\/exp_/);
  assert.equal(await page.textContent('h1'), XSS_NAME);
  assert.deepEqual(page.problems, []);
});

test('compare shows the experiments side by side', async () => {
  const a = await submit({ name: 'local', map: 'thesis-3x3', agents: 2, reward: 'local', runs: 2, evaluation_episodes: 50, optimizer: { max_updates: 40 } });
  const b = await submit({ name: 'global', map: 'thesis-3x3', agents: 2, reward: 'global', runs: 2, evaluation_episodes: 50, optimizer: { max_updates: 40 } });
  await finished(a);
  await finished(b);
  const page = await openPage();
  await page.goto(base + '/');
  await page.check(`#row-${a} input`);
  await page.check(`#row-${b} input`);
  await page.click('text=compare selected');
  await page.waitForURL(/\/compare/);
  assert.equal(await page.locator('table tr').count(), 3);
  assert.equal(await page.locator('svg polygon.band').count(), 2);
  await shot(page, 'compare');
  assert.deepEqual(page.problems, []);
});
