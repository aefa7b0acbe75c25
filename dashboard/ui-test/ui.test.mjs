// Headless Chromium against a running `avery demo`: load the page, see the API refuse it before
// login, log in through the page's form, type a prompt, send it to the fleet, and see the text
// answer and the mask appear, see the fleet fly on the map with the answers pinned and select a
// drone by clicking it there; then measure render time under the load of the demo's simulated
// drones, and log out. Screenshots and a JSON report go to $UI_OUT.
//
//   AVERY_USER=operator AVERY_PASSWORD=... node ui.test.mjs http://127.0.0.1:PORT
import { chromium } from "playwright-core";
import { mkdirSync, writeFileSync } from "node:fs";

const url = process.argv[2];
const out = process.env.UI_OUT || "/tmp/avery-ui";
const sims = Number(process.env.SIM_UAVS || "0");
const user = process.env.AVERY_USER, password = process.env.AVERY_PASSWORD;
mkdirSync(out, { recursive: true });
const fail = (msg) => { console.error("ui test: FAIL: " + msg); process.exit(1); };
if (!user || !password) fail("set AVERY_USER and AVERY_PASSWORD (run.sh takes them from the demo's `login:` line)");

const browser = await chromium.launch({ executablePath: process.env.CHROMIUM || "/usr/bin/chromium", args: ["--no-sandbox", "--disable-gpu"] });
try {
  const page = await browser.newPage({ viewport: { width: 1400, height: 950 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  const t0 = Date.now();
  await page.goto(url, { waitUntil: "load" });
  const loadMs = Date.now() - t0;

  // Before login: the form is shown and the API answers 401.
  await page.waitForSelector("#login-form", { state: "visible", timeout: 10000 });
  const before = await page.evaluate(() => Promise.all(["/api/fleet", "/api/answers", "/api/intents"].map((p) => fetch(p).then((r) => r.status))));
  if (before.some((s) => s !== 401)) fail(`before login the API answered ${before} (want 401)`);
  await page.screenshot({ path: `${out}/00-login.png` });
  // A wrong password: the server's message, and still no session.
  await page.fill("#login-user", user);
  await page.fill("#login-password", password + "-wrong");
  await page.click("#login-submit");
  await page.waitForFunction(() => /wrong/i.test(document.querySelector("#login-error").textContent), null, { timeout: 10000 });
  // The right one: the form goes, the user and role show, the API answers through the cookie.
  await page.fill("#login-password", password);
  await page.click("#login-submit");
  await page.waitForSelector("#login", { state: "hidden", timeout: 10000 });
  await page.waitForFunction((u) => document.querySelector("#whoami").textContent.startsWith(u + " · operator"), user, { timeout: 5000 });
  if ((await page.evaluate(() => fetch("/api/fleet").then((r) => r.status))) !== 200) fail("after login /api/fleet is not 200");
  if (await page.isDisabled("#send")) fail("an operator's composer is disabled");
  // The fleet is live: the three real drones' cards, online.
  await page.waitForFunction(() => ["uav-1", "uav-2", "uav-3"].every((id) => document.querySelector(`#card-${id} .dot.on`)), null, { timeout: 60000 });
  await page.screenshot({ path: `${out}/01-fleet.png` });

  // A Context question to the fleet: detected as context before sending.
  await page.keyboard.press("/");
  await page.keyboard.type("How many people are on the roofs?");
  await page.waitForFunction(() => document.querySelector("#detected").textContent.startsWith("context"), null, { timeout: 5000 });
  await page.selectOption("#target", "fleet");
  await page.keyboard.press("Control+Enter");
  await page.waitForFunction(() => /^sent /.test(document.querySelector("#send-status").textContent), null, { timeout: 10000 });
  const textIntent = (await page.textContent("#send-status")).split(" ")[1];
  await page.waitForSelector(`.answer.text[data-intent="${textIntent}"]`, { timeout: 60000 });

  // An Insight request to the fleet: detected as insight, answered with masks drawn over frames.
  await page.fill("#prompt", "Outline all the roofs");
  await page.waitForFunction(() => document.querySelector("#detected").textContent.startsWith("insight"), null, { timeout: 5000 });
  await page.click("#send");
  await page.waitForFunction(() => /^sent /.test(document.querySelector("#send-status").textContent) && !document.querySelector("#send-status").textContent.includes(window.__lastText), null, { timeout: 10000 }).catch(() => {});
  const maskIntent = (await page.textContent("#send-status")).split(" ")[1];
  if (maskIntent === textIntent) fail("the Insight request was not sent");
  await page.waitForSelector(`.answer.mask[data-intent="${maskIntent}"] img`, { timeout: 90000 });
  await page.waitForFunction((id) => { const img = document.querySelector(`.answer.mask[data-intent="${id}"] img`); return img && img.complete && img.naturalWidth > 0; }, maskIntent, { timeout: 30000 });

  // The map: every drone placed (they fly their survey cells), answers pinned where their
  // frames were taken, and a click on a drone selects it on the whole page.
  await page.waitForFunction((n) => window.__avery?.map?.drones.length >= n, 3 + sims, { timeout: 30000 });
  await page.waitForFunction(() => window.__avery.map.pins.length > 0, null, { timeout: 30000 });
  const where = () => page.evaluate(() => window.__avery.map.drones.find((d) => d.id === "uav-1"));
  const cardCount = await page.evaluate(() => document.querySelectorAll(".card").length);
  const pos0 = await page.evaluate(() => fetch("/api/fleet").then((r) => r.json()).then((f) => f.uavs.find((u) => u.id === "uav-1").position));
  await page.waitForTimeout(2500);
  const pos1 = await page.evaluate(() => fetch("/api/fleet").then((r) => r.json()).then((f) => f.uavs.find((u) => u.id === "uav-1").position));
  if (!pos0 || !pos1) fail("uav-1 reports no position");
  if (pos0.lat_deg === pos1.lat_deg && pos0.lon_deg === pos1.lon_deg) fail("uav-1 did not move in 2.5 s");
  const box = await page.locator("#map-canvas").boundingBox();
  // The drones move (and the view may refit) between reading a marker's place and the click.
  let picked = false;
  for (let attempt = 0; attempt < 3 && !picked; attempt++) {
    const target = await page.evaluate(() => window.__avery.map.drones.find((d) => d.id === "uav-2"));
    if (!target) fail("uav-2 is not on the map");
    await page.mouse.click(box.x + target.x, box.y + target.y);
    picked = await page.waitForFunction(() => document.querySelector("#card-uav-2").classList.contains("selected") && document.querySelector("#timeline-uav").textContent === "uav-2", null, { timeout: 2000 }).then(() => true, () => false);
  }
  if (!picked) fail("clicking uav-2 on the map did not select it");
  const marked = await page.evaluate(() => [...document.querySelectorAll(".answer")].map((a) => [a.dataset.uav, a.classList.contains("mine")]));
  if (marked.some(([uav, mine]) => mine !== (uav === "uav-2"))) fail("the feed does not mark uav-2's answers (and only those): " + JSON.stringify(marked.slice(0, 6)));
  if ((await page.$$(".card.selected")).length !== 1) fail("more than one card selected");
  if (!(await where())) fail("uav-1 left the map");
  await page.locator("#map").screenshot({ path: `${out}/04-map.png` });
  const mapReport = await page.evaluate(() => ({ drones: window.__avery.map.drones.length, pins: window.__avery.map.pins.length, grid_m: window.__avery.map.grid_m }));
  console.log("map: " + JSON.stringify({ ...mapReport, cards: cardCount }));

  // The one-click override: a context-looking prompt sent as insight.
  await page.fill("#prompt", "Is the bridge still standing?");
  await page.waitForFunction(() => document.querySelector("#detected").textContent.startsWith("context"), null, { timeout: 5000 });
  await page.click("#override");
  if (!(await page.textContent("#detected")).startsWith("insight")) fail("the override did not switch the level");
  await page.click("#override");

  // A prompt the classifier cannot call is flagged before sending; a clear one is not.
  await page.fill("#prompt", "hello");
  await page.waitForFunction(() => document.querySelector("#confidence").classList.contains("unsure") && /unsure \(\d+%\)/.test(document.querySelector("#confidence").textContent), null, { timeout: 5000 });
  await page.fill("#prompt", "Highlight the people on the red roof");
  await page.waitForFunction(() => document.querySelector("#detected").textContent.startsWith("insight") && /^\d+% sure$/.test(document.querySelector("#confidence").textContent), null, { timeout: 5000 });

  // Bad input: an empty prompt gets a message, nothing is sent.
  await page.fill("#prompt", "   ");
  await page.click("#send");
  await page.waitForFunction(() => document.querySelector("#send-status").classList.contains("error"), null, { timeout: 5000 });

  // Render time under load: the page's own measurements over 10 s.
  await page.evaluate(() => { window.__avery.renderMs = []; window.__avery.events = 0; window.__avery.renders = 0; });
  const start = Date.now();
  await page.waitForTimeout(10000);
  const m = await page.evaluate(() => ({ ...window.__avery, cards: document.querySelectorAll(".card").length }));
  const secs = (Date.now() - start) / 1000;
  const sorted = [...m.renderMs].sort((a, b) => a - b);
  const q = (p) => sorted.length ? sorted[Math.min(sorted.length - 1, Math.floor(p * sorted.length))] : null;
  const report = { url, load_ms: loadMs, cards: m.cards, simulated_uavs: sims, map: mapReport, sse_events_per_s: m.events / secs, renders_per_s: m.renders / secs, render_ms_median: q(0.5), render_ms_p95: q(0.95), render_ms_max: sorted.at(-1) ?? null, page_errors: errors };
  await page.screenshot({ path: `${out}/02-answers.png` });
  await page.locator(`.answer.mask[data-intent="${maskIntent}"]`).first().screenshot({ path: `${out}/03-mask-answer.png` });
  writeFileSync(`${out}/report.json`, JSON.stringify(report, null, 2));
  console.log(JSON.stringify(report));
  if (errors.length) fail("page errors: " + errors.join("; "));
  if (m.cards < 3 + sims) fail(`${m.cards} cards for ${3 + sims} drones`);
  if (report.render_ms_p95 != null && report.render_ms_p95 > 50) fail(`render p95 ${report.render_ms_p95} ms`);

  // The intents carry who sent them; logging out brings the form back and the API refuses again.
  const mine = await page.evaluate(() => fetch("/api/intents").then((r) => r.json()));
  if (!mine.intents.length || mine.intents.some((i) => i.operator !== user)) fail("intents without their operator: " + JSON.stringify(mine.intents.slice(0, 3)));
  await page.click("#logout");
  await page.waitForSelector("#login-form", { state: "visible", timeout: 10000 });
  if ((await page.evaluate(() => fetch("/api/fleet").then((r) => r.status))) !== 401) fail("after logout /api/fleet is not 401");
  console.log(`ui test: ok (screenshots in ${out})`);
} finally {
  await browser.close();
}
