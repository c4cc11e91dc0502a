// Drives the operator console in Debian's headless Chromium (playwright-core, no downloaded
// browser) against a running server; tests/e2e/console.rs starts the server, stores the maps and
// runs this script with what it expects. Exit 0 when every check passes; the failure otherwise.
//
//   node console.test.mjs --url http://127.0.0.1:PORT --key KEY --nodes N --edges E
//        --jobs J --component ID --live-ply FILE --out DIR
//
// Checks: a wrong key is refused; sign-in shows the graph with N maps and E edges; the job page
// lists the J jobs, all done, and filters them by state; the 3D view
// of component ID renders a non-blank canvas; a map uploaded meanwhile (through the API, by
// this script) appears without a reload; an edge opens the inspector; Swagger UI at /docs
// shows every operation of /openapi.json. No request leaves the server, none carries the key,
// no page error or console error (a CSP violation is one). Screenshots go to DIR.

import { chromium } from "playwright-core";
import { readFileSync, mkdirSync } from "node:fs";

const args = Object.fromEntries(
  process.argv.slice(2).reduce((acc, a, i, all) => (a.startsWith("--") ? [...acc, [a.slice(2), all[i + 1]]] : acc), []),
);
for (const need of ["url", "key", "nodes", "edges", "jobs", "component", "live-ply", "out"]) {
  if (!args[need]) throw new Error(`missing --${need}`);
}
mkdirSync(args.out, { recursive: true });

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
});
const timeout = 20000;
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
  const problems = [];
  page.on("pageerror", (e) => problems.push(`page error: ${e.message}`));
  page.on("console", (m) => { if (m.type() === "error") problems.push(`console: ${m.text()}`); });
  const requests = [];
  page.on("request", (r) => requests.push(r.url()));

  await page.goto(`${args.url}/console`);
  await page.fill("#key", "csfm_wrong");
  await page.click("#sign-in-form button[type=submit]");
  await page.waitForFunction(() => document.querySelector("#sign-in-error").textContent.length > 0, null, { timeout });
  const refused = await page.textContent("#sign-in-error");
  if (!/unknown/.test(refused)) throw new Error(`a wrong key gave "${refused}"`);
  problems.length = 0; // the 401 of the wrong key is logged by the browser

  await page.fill("#key", args.key);
  await page.click("#sign-in-form button[type=submit]");
  const summary = `#graph-summary[data-nodes="${args.nodes}"][data-edges="${args.edges}"]`;
  await page.waitForSelector(summary, { timeout });
  await page.waitForSelector("#sign-in", { state: "hidden", timeout });
  const lines = await page.$$eval("svg line.edge", (ls) => ls.map((l) => l.dataset.status));
  if (lines.length !== Number(args.edges)) throw new Error(`${lines.length} edge lines drawn, expected ${args.edges}`);
  await page.screenshot({ path: `${args.out}/graph.png` });

  // The inspector of the first edge.
  // (A line's box can be zero wide, which Playwright calls invisible: dispatch the click.)
  await page.dispatchEvent("svg line.edge", "click");
  await page.waitForFunction(() => /method/.test(document.querySelector("#inspector-fields").textContent), null, { timeout });
  await page.screenshot({ path: `${args.out}/inspector.png` });
  await page.click("#inspector-close");

  // The job queue: every job, done; the state filter narrows it.
  const rows = "#jobs-table tbody tr";
  const rowCount = (n) => page.waitForFunction(([sel, k]) => document.querySelectorAll(sel).length === k, [rows, n], { timeout });
  await page.click('nav button[data-view="jobs"]');
  await rowCount(Number(args.jobs));
  const states = await page.$$eval(rows, (rs) => rs.map((r) => r.dataset.state));
  if (states.some((st) => st !== "done")) throw new Error(`job states ${states.join(", ")}, expected all done`);
  await page.screenshot({ path: `${args.out}/jobs.png` });
  await page.selectOption("#jobs-state", "failed");
  await rowCount(0);
  await page.selectOption("#jobs-state", "done");
  await rowCount(Number(args.jobs));
  await page.selectOption("#jobs-state", "");

  // The 3D view of the component: a canvas with drawn (non-black) pixels.
  await page.click('nav button[data-view="view3d"]');
  await page.selectOption("#component-select", args.component);
  await page.click("#component-show");
  await page.waitForSelector("#canvas[data-rendered]", { timeout });
  const drawn = await page.evaluate(() => {
    const gl = document.querySelector("#canvas");
    const c = document.createElement("canvas");
    c.width = gl.width; c.height = gl.height;
    const ctx = c.getContext("2d");
    ctx.drawImage(gl, 0, 0);
    const px = ctx.getImageData(0, 0, c.width, c.height).data;
    let lit = 0;
    for (let i = 0; i < px.length; i += 4) if (px[i] + px[i + 1] + px[i + 2] > 60) lit++;
    return { lit, points: Number(gl.dataset.points) };
  });
  if (drawn.lit < 200) throw new Error(`the 3D view is blank (${drawn.lit} lit pixels of ${drawn.points} points)`);
  await page.screenshot({ path: `${args.out}/view3d.png` });

  // A map uploaded through the API appears in the maps view without a reload.
  await page.click('nav button[data-view="maps"]');
  const body = readFileSync(args["live-ply"]);
  const r = await fetch(`${args.url}/v1/maps?name=live&auto_merge=false&up=0,2,0&metric=true`, {
    method: "POST", body, headers: { authorization: `Bearer ${args.key}` },
  });
  if (r.status !== 201) throw new Error(`the live upload answered ${r.status}: ${await r.text()}`);
  const live = (await r.json()).id;
  await page.waitForSelector(`#maps-table tr[data-map="${live}"]`, { timeout });
  const frame = await page.textContent(`#maps-table tr[data-map="${live}"] td.device-frame`);
  if (frame !== "up 0.00, 1.00, 0.00 · metric") throw new Error(`the map list shows its device frame as ${JSON.stringify(frame)}`);
  await page.waitForSelector(`#graph-summary[data-nodes="${Number(args.nodes) + 1}"]`, { state: "attached", timeout });
  await page.screenshot({ path: `${args.out}/maps.png` });

  // Deleting it asks first; cancelling keeps it, accepting removes it.
  page.once("dialog", (d) => d.dismiss());
  await page.click(`#maps-table tr[data-map="${live}"] button.delete`);
  await page.waitForTimeout(300);
  if (!(await page.$(`#maps-table tr[data-map="${live}"]`))) throw new Error("a cancelled delete removed the map");
  page.once("dialog", (d) => d.accept());
  await page.click(`#maps-table tr[data-map="${live}"] button.delete`);
  await page.waitForSelector(`#maps-table tr[data-map="${live}"]`, { state: "detached", timeout });

  // Swagger UI at /docs renders every operation of the served contract.
  const spec = await (await fetch(`${args.url}/openapi.json`)).json();
  const ops = Object.values(spec.paths).reduce((n, p) => n + Object.keys(p).length, 0);
  await page.goto(`${args.url}/docs`);
  await page.waitForFunction((n) => document.querySelectorAll(".opblock").length === n, ops, { timeout });
  await page.screenshot({ path: `${args.out}/docs.png` });

  const leaked = requests.filter((u) => u.includes(args.key) || !u.startsWith(args.url));
  if (leaked.length) throw new Error(`requests that carry the key or leave the server: ${leaked.join(", ")}`);
  if (problems.length) throw new Error(problems.join("\n"));
  console.log(JSON.stringify({ ok: true, operations: ops, edges: lines, lit_pixels: drawn.lit, points: drawn.points, requests: requests.length }));
} finally {
  await browser.close();
}
