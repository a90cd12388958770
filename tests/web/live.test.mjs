// The Foxglove live view as an independent client sees it: @foxglove/ws-protocol (which offers
// only the older `foxglove.websocket.v1` subprotocol name) against a real `hilare serve`.
import { test, before, after } from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import { mkdtempSync, existsSync } from "node:fs";
import { tmpdir } from "node:os";
import { join, dirname } from "node:path";
import { fileURLToPath } from "node:url";
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const root = join(dirname(fileURLToPath(import.meta.url)), "..", "..");
const bin = process.env.HILARE_BIN || [join(root, "target", "release", "hilare"), join(root, "target", "debug", "hilare")].find(existsSync);

let server, base, live;

before(async () => {
  assert.ok(bin, "build hilare first (cargo build), or set HILARE_BIN");
  const logs = mkdtempSync(join(tmpdir(), "hilare-live-"));
  server = spawn(bin, ["serve", "--listen", "127.0.0.1:0", "--foxglove", "127.0.0.1:0", "--log-dir", logs], { stdio: ["ignore", "pipe", "inherit"] });
  [base, live] = await new Promise((resolve, reject) => {
    let out = "";
    server.stdout.on("data", (d) => {
      out += d;
      const http = out.match(/listening on (http:\/\/\S+)/);
      const ws = out.match(/live view on (ws:\/\/\S+)/);
      if (http && ws) resolve([http[1], ws[1]]);
    });
    server.on("exit", (c) => reject(new Error(`hilare serve exited with ${c}`)));
    setTimeout(() => reject(new Error("hilare serve did not start")), 30000);
  });
});

after(() => {
  if (server) server.kill("SIGINT");
});

async function until(what, check, ms = 20000) {
  const t0 = Date.now();
  for (;;) {
    const v = await check();
    if (v) return v;
    if (Date.now() - t0 > ms) throw new Error(`timed out: ${what}`);
    await new Promise((r) => setTimeout(r, 100));
  }
}

const getJson = async (path) => (await fetch(base + path)).json();

/** A live-view client that subscribes to `topics` as soon as they are advertised. */
function watch(topics) {
  const ws = new WebSocket(live, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  const client = new FoxgloveClient({ ws });
  const got = { channels: new Map(), messages: new Map(), protocol: null };
  const subs = new Map();
  ws.on("open", () => (got.protocol = ws.protocol));
  client.on("advertise", (channels) => {
    for (const ch of channels) {
      got.channels.set(ch.topic, ch);
      if (topics.includes(ch.topic)) subs.set(client.subscribe(ch.id), ch.topic);
    }
  });
  client.on("message", ({ subscriptionId, data }) => {
    const topic = subs.get(subscriptionId);
    const list = got.messages.get(topic) ?? [];
    list.push(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    got.messages.set(topic, list);
  });
  return { got, close: () => client.close() };
}

test("a client gets the plan whether it subscribed before the upload or after it", { timeout: 90000 }, async () => {
  await until("the robot's link", async () => (await getJson("/api/v1/robots/sim-1")).link_state === "up");
  const topics = ["/sim-1/plan", "/sim-1/plan_mm"];
  const early = watch(topics);
  // Advertised when the robot was configured: before any plan or message on them.
  await until("the early client's advertisements", () => topics.every((t) => early.got.channels.has(t)));
  assert.equal(early.got.protocol, "foxglove.websocket.v1", "answered under the name it offered");
  const plan = early.got.channels.get("/sim-1/plan");
  assert.equal(plan.schemaName, "foxglove.PosesInFrame");
  assert.equal(plan.encoding, "protobuf");
  assert.equal(early.got.channels.get("/sim-1/odom").schemaName, "foxglove.PoseInFrame");
  assert.equal(early.got.channels.get("/tf").schemaName, "foxglove.FrameTransform");

  const rectangle = [[200, 200], [600, 200], [600, 500], [200, 500]].map(([x_mm, y_mm]) => ({ x_mm, y_mm }));
  const put = await fetch(`${base}/api/v1/robots/sim-1/plan`, { method: "PUT", headers: { "content-type": "application/json" }, body: JSON.stringify({ waypoints: rectangle }) });
  assert.equal(put.status, 202);
  const { plan_id } = await put.json();
  await until("the plan committed", async () => (await getJson("/api/v1/robots/sim-1/plan")).state === "ready");

  const late = watch(topics);
  for (const [who, c] of [["early", early], ["late", late]]) {
    await until(`the ${who} client's plan`, () => topics.every((t) => c.got.messages.get(t)?.length));
    const mm = JSON.parse(new TextDecoder().decode(c.got.messages.get("/sim-1/plan_mm").at(-1)));
    assert.equal(mm.plan_id, plan_id, who);
    assert.deepEqual(mm.waypoints, rectangle, who);
    assert.ok(c.got.messages.get("/sim-1/plan").at(-1).length > 4 * 3 * 8, `${who}: four poses in the protobuf plan`);
  }
  assert.equal(late.got.messages.get("/sim-1/plan_mm").length, 1, "the late client gets the latest plan once");
  early.close();
  late.close();
});
