// Drives the viewer page `kubm serve` serves, in Debian's headless Chromium,
// as a user would: waits for the first episode's frame, takes screenshots,
// drags the threshold slider, scrubs frames with the arrow keys. Writes the
// screenshots into OUT_DIR and prints one JSON object with what it saw (the
// page's #kubm_status at each point, and timings). The Rust test judges it.
//
//   node tests/web/browser.mjs URL OUT_DIR [--scrub N] [--size WIDTHxHEIGHT]
import { chromium } from "playwright-core";
import { writeFileSync } from "node:fs";
import { join } from "node:path";

const [url, outDir, ...rest] = process.argv.slice(2);
if (!url || !outDir) {
  console.error("usage: node browser.mjs URL OUT_DIR [--scrub N] [--size WIDTHxHEIGHT]");
  process.exit(2);
}
const scrubIdx = rest.indexOf("--scrub");
const scrubSteps = scrubIdx >= 0 ? Number(rest[scrubIdx + 1]) : 30;
const sizeIdx = rest.indexOf("--size");
const [width, height] = (sizeIdx >= 0 ? rest[sizeIdx + 1] : "1280x800").split("x").map(Number);
const timeoutMs = 120000;

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
  ],
});
const result = { console: [], errors: [] };
try {
  const page = await browser.newPage({ viewport: { width, height } });
  page.on("console", (m) => result.console.push(`${m.type()}: ${m.text()}`));
  page.on("pageerror", (e) => result.errors.push(String(e)));
  const status = async () => {
    const t = await page.locator("#kubm_status").textContent();
    return t ? JSON.parse(t) : null;
  };
  const waitFor = async (what, pred) => {
    const start = Date.now();
    for (;;) {
      const s = await status();
      if (s && pred(s)) return s;
      if (Date.now() - start > timeoutMs) {
        throw new Error(`timed out waiting for ${what}; last status ${JSON.stringify(s)}`);
      }
      await page.waitForTimeout(100);
    }
  };

  const navStart = Date.now();
  await page.goto(url, { waitUntil: "load" });
  const loaded = await waitFor(
    "the first episode's frame and the end of loading",
    (s) => s.first_episode_frame_ms !== null && !s.loading,
  );
  result.wall_ms_to_loaded = Date.now() - navStart;
  // Let a few frames settle before the picture.
  await page.waitForTimeout(500);
  result.loaded = await status();
  writeFileSync(join(outDir, "loaded.png"), await page.screenshot());

  // Drag the threshold slider from its middle to its left end.
  const r = loaded.threshold_slider;
  if (!r) throw new Error("the page published no threshold slider");
  const y = (r[1] + r[3]) / 2;
  const handle = r[0] + (r[2] - r[0]) * (loaded.threshold_px / 60.0);
  await page.mouse.move(handle, y);
  await page.mouse.down();
  await page.mouse.move(r[0] + 2, y, { steps: 8 });
  await page.mouse.up();
  result.after_drag = await waitFor(
    "the threshold to change",
    (s) => Math.abs(s.threshold_px - loaded.threshold_px) > 1e-6,
  );
  await page.waitForTimeout(300);
  result.after_drag = await status();
  writeFileSync(join(outDir, "threshold.png"), await page.screenshot());

  // Scrub: focus the canvas, then step frames with the arrow key.
  await page.mouse.click(700, 400);
  const before = await status();
  const t0 = Date.now();
  for (let i = 0; i < scrubSteps; i++) {
    await page.keyboard.press("ArrowRight");
    await page.evaluate(() => new Promise((r) => requestAnimationFrame(() => r())));
  }
  result.scrub_wall_ms = Date.now() - t0;
  result.scrub_steps = scrubSteps;
  result.before_scrub = before;
  result.after_scrub = await status();
  result.link = await page.evaluate(() => location.hash);
  writeFileSync(join(outDir, "scrubbed.png"), await page.screenshot());

  // Playback redraws every frame: the page's frame rate, rendering included.
  const p0 = await status();
  const w0 = Date.now();
  await page.keyboard.press("Space");
  await page.waitForTimeout(3000);
  await page.keyboard.press("Space");
  const p1 = await status();
  result.playback = {
    wall_ms: Date.now() - w0,
    frames_drawn: p1.frames - p0.frames,
    app_ms: p1.mean_frame_ms * p1.frames - p0.mean_frame_ms * p0.frames,
    episode_frames_advanced: p1.frame - p0.frame,
  };

  // The model-health panel (M) and the tuning window (T) open in the page.
  await page.keyboard.press("m");
  await page.keyboard.press("t");
  result.panels = await waitFor("the health panel and the tuning window", (s) => s.show_health && s.show_tuning);
  await page.waitForTimeout(1000);
  writeFileSync(join(outDir, "panels.png"), await page.screenshot());
} catch (e) {
  result.errors.push(String(e && e.stack ? e.stack : e));
} finally {
  await browser.close();
}
console.log(JSON.stringify(result));
