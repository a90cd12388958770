// What the browser tests share: the `hilare` binary, `hilare serve` started and read until it
// listens, Debian's chromium launched as CI runs it, and the arena's mm ↔ screen helpers.
import { spawn } from "node:child_process";
import { mkdtempSync, existsSync } from "node:fs";
import { createServer } from "node:net";
import { tmpdir } from "node:os";
import { join, dirname } from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

/** The repository's root. */
export const root = join(dirname(fileURLToPath(import.meta.url)), "..", "..");

/** The `hilare` binary under test: HILARE_BIN, else the release build, else the debug one. */
export const bin = process.env.HILARE_BIN || [join(root, "target", "release", "hilare"), join(root, "target", "debug", "hilare")].find(existsSync);

/** Starts `hilare serve` with these extra arguments; resolves to { proc, base } once it listens. */
export function serve(...extra) {
  const logs = mkdtempSync(join(tmpdir(), "hilare-ui-"));
  const proc = spawn(bin, ["serve", "--listen", "127.0.0.1:0", "--no-foxglove", "--log-dir", logs, ...extra], { stdio: ["ignore", "pipe", "inherit"] });
  return new Promise((resolve, reject) => {
    let out = "";
    const onData = (d) => {
      out += d;
      const m = out.match(/listening on (http:\/\/\S+)/);
      if (m) {
        // "listening on" is the last line it prints: stop reading, as the Rust tests do.
        proc.stdout.off("data", onData);
        proc.stdout.resume();
        resolve({ proc, base: m[1] });
      }
    };
    proc.stdout.on("data", onData);
    proc.on("exit", (c, sig) => reject(new Error(`hilare serve exited with ${c ?? sig}`)));
    setTimeout(() => reject(new Error("hilare serve did not start")), 30000);
  });
}

/** A loopback TCP port free at the time of asking. */
export function freePort() {
  return new Promise((resolve, reject) => {
    const s = createServer();
    s.once("error", reject);
    s.listen(0, "127.0.0.1", () => {
      const { port } = s.address();
      s.close(() => resolve(port));
    });
  });
}

/** Headless Debian chromium, with the flags CI runs it with. */
export function launch() {
  return chromium.launch({
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-quic", "--no-first-run", "--disable-component-update", "--disable-sync"],
  });
}

/** A page of the UI at `base`, its selected robot's link up; console errors are collected. */
export async function open(browser, base, viewport = { width: 1280, height: 800 }) {
  const page = await browser.newPage({ viewport });
  page.consoleErrors = [];
  page.on("console", (m) => { if (m.type() === "error") page.consoleErrors.push(m.text()); });
  page.on("pageerror", (e) => page.consoleErrors.push(String(e)));
  await page.goto(base);
  await page.waitForFunction(() => document.getElementById("link").textContent.startsWith("up"), null, { timeout: 20000 });
  return page;
}

/** The page coordinates of arena point (x, y) in mm. */
export async function screen(p, x, y) {
  const box = await p.locator("#arena").boundingBox();
  const [sx, sy] = await p.evaluate(([x, y]) => window.hilare.toScreen(x, y), [x, y]);
  return [box.x + sx, box.y + sy];
}

/** Clicks arena point (x, y) in mm. */
export async function clickWorld(p, x, y) {
  await p.mouse.click(...(await screen(p, x, y)));
}

/** The trimmed text of element `id`. */
export async function text(p, id) {
  return (await p.locator(`#${id}`).textContent()).trim();
}
