// A third-party client of the Foxglove WebSocket protocol, for the tests of `agentd view`.
//
//   node ws_client.mjs URL SECONDS TOPIC...
//
// Connects to URL (ws://127.0.0.1:PORT: a loopback address only) with @foxglove/ws-protocol's
// FoxgloveClient over the `ws` package, offering the client's SUPPORTED_SUBPROTOCOL
// ("foxglove.websocket.v1") and "foxglove.sdk.v1": the foxglove-sdk servers (0.30 here) accept
// only the second, the same protocol under its new name, and answer HTTP 400 to a client that
// offers the first alone (since ws-protocol 0.7.5 the client leaves the choice to the socket).
// It subscribes to every advertised channel whose topic is one of TOPIC, decodes each message
// with the schema its channel advertised (protobuf: a protobufjs Root built from the advertised
// base64 FileDescriptorSet, the type named by schemaName; json: JSON.parse), and prints one
// JSON line per message on stdout:
//
//   {"topic": T, "receive_time_ns": N, "schema": S, "message": M}
//
// N is the message's timestamp field of the protocol (ns, an exact integer). M is what a test
// needs of the decoded message:
//   foxglove.SceneUpdate   {"entities": [id, ...], "agents": {id: [x, y, z]}}: every entity's
//                          id, and for each entity "agent/<id>" its first cylinder's position
//   foxglove.PosesInFrame  {"frame_id": F, "positions": [[x, y, z], ...]}
//   other protobuf         the whole message (int64 as strings)
//   json                   the object
//
// Once connected it says so on stderr ("ws_client: connected ..."), and writes the server's
// status messages there too. It exits 0 after SECONDS, or on SIGTERM or SIGINT once connected,
// with a one-line tally on stderr. It exits non-zero with a message on stderr when the
// arguments are wrong (2); the connection fails, closes early, or a signal comes before it is
// connected (3); a message does not decode with its advertised schema (4). Asked topics that
// were never advertised are named on stderr but are no error: the caller checks what came.

import wsProtocol from "@foxglove/ws-protocol"; // CommonJS: its exports through the default import
import protobuf from "protobufjs";
import "protobufjs/ext/descriptor.js"; // adds Root.fromDescriptor
import { WebSocket } from "ws";

const { FoxgloveClient } = wsProtocol;
const MAX_SECONDS = 3600;
// the foxglove-sdk servers' name of the same protocol
const SDK_SUBPROTOCOL = "foxglove.sdk.v1";
const LOOPBACK = new Set(["127.0.0.1", "localhost", "[::1]"]);

function fail(status, text) {
  process.stderr.write(`ws_client: ${text}\n`);
  process.exit(status);
}

function parseArgs(argv) {
  if (argv.length < 3) fail(2, "usage: node ws_client.mjs URL SECONDS TOPIC...");
  const [url, secondsText, ...topics] = argv;
  let parsed;
  try {
    parsed = new URL(url);
  } catch {
    fail(2, `${url}: not a URL`);
  }
  if (parsed.protocol !== "ws:" || !LOOPBACK.has(parsed.hostname)) fail(2, `${url}: expected ws://127.0.0.1:PORT (a loopback address)`);
  const seconds = Number(secondsText);
  if (!Number.isFinite(seconds) || seconds <= 0 || seconds > MAX_SECONDS) fail(2, `SECONDS ${secondsText}: expected a number in (0, ${MAX_SECONDS}]`);
  return { url, seconds, topics: new Set(topics) };
}

function xyz(v) {
  return [v?.x ?? 0, v?.y ?? 0, v?.z ?? 0];
}

const REDUCERS = {
  "foxglove.SceneUpdate": (m) => {
    const agents = {};
    for (const e of m.entities ?? []) {
      if (e.id.startsWith("agent/") && e.cylinders?.length) agents[e.id.slice("agent/".length)] = xyz(e.cylinders[0].pose?.position);
    }
    return { entities: (m.entities ?? []).map((e) => e.id), agents };
  },
  "foxglove.PosesInFrame": (m) => ({ frame_id: m.frame_id, positions: (m.poses ?? []).map((p) => xyz(p.position)) }),
};

/** A function bytes -> reduced object for one advertised channel (throws on what it cannot decode). */
function decoderFor(channel) {
  const text = new TextDecoder("utf-8", { fatal: true });
  if (channel.encoding === "json") return (bytes) => JSON.parse(text.decode(bytes));
  if (channel.encoding === "protobuf") {
    if ((channel.schemaEncoding ?? "protobuf") !== "protobuf") throw new Error(`schema encoding ${channel.schemaEncoding} for protobuf messages`);
    const root = protobuf.Root.fromDescriptor(Buffer.from(channel.schema, "base64"), { keepCase: true });
    const type = root.lookupType(channel.schemaName);
    const reduce = REDUCERS[channel.schemaName] ?? ((m) => m);
    return (bytes) => reduce(type.toObject(type.decode(bytes), { defaults: true, longs: String, enums: String }));
  }
  throw new Error(`message encoding ${channel.encoding} is not supported`);
}

function main() {
  const { url, seconds, topics } = parseArgs(process.argv.slice(2));
  const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL, SDK_SUBPROTOCOL]);
  const client = new FoxgloveClient({ ws });
  const subs = new Map(); // subscription id -> {topic, schema, decode}
  const subscribed = new Set(); // channel ids
  const counts = {};
  let opened = false;
  let done = false;

  function finish(status, text) {
    if (done) return;
    done = true;
    clearTimeout(timer);
    ws.terminate();
    if (status !== 0) fail(status, text);
    const missing = [...topics].filter((t) => !(t in counts));
    process.stderr.write(`ws_client: ${text}; received ${JSON.stringify(counts)}${missing.length ? `; nothing on ${missing.join(", ")}` : ""}\n`);
    process.exit(0); // stdout and stderr are synchronous for files and pipes: nothing is lost
  }

  const timer = setTimeout(() => {
    if (!opened) finish(3, `${url}: not connected within ${seconds} s`);
    else finish(0, `${seconds} s`);
  }, seconds * 1000);

  function onSignal(name) {
    if (!opened) finish(3, `${url}: ${name} before connected`);
    else finish(0, name);
  }
  process.on("SIGTERM", () => onSignal("SIGTERM"));
  process.on("SIGINT", () => onSignal("SIGINT"));

  client.on("open", () => {
    opened = true;
    process.stderr.write(`ws_client: connected to ${url} on subprotocol ${ws.protocol}\n`);
  });
  client.on("status", ({ level, message }) => {
    process.stderr.write(`ws_client: server status (level ${level}): ${message}\n`);
  });
  client.on("error", (err) => finish(3, `${url}: ${err?.message ?? err}`));
  client.on("close", () => finish(3, `${url}: the connection closed before ${seconds} s`));
  client.on("advertise", (channels) => {
    for (const ch of channels) {
      if (!topics.has(ch.topic) || subscribed.has(ch.id)) continue;
      let decode;
      try {
        decode = decoderFor(ch);
      } catch (err) {
        finish(4, `${ch.topic}: cannot use the advertised schema ${ch.schemaName}: ${err.message}`);
        return;
      }
      subscribed.add(ch.id);
      subs.set(client.subscribe(ch.id), { topic: ch.topic, schema: ch.schemaName, decode });
    }
  });
  client.on("unadvertise", (ids) => {
    for (const id of ids) subscribed.delete(id);
  });
  client.on("message", ({ subscriptionId, timestamp, data }) => {
    if (done) return;
    const sub = subs.get(subscriptionId);
    if (sub === undefined) return;
    let message;
    try {
      message = sub.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    } catch (err) {
      finish(4, `${sub.topic}: a message does not decode with the advertised schema ${sub.schema}: ${err.message}`);
      return;
    }
    counts[sub.topic] = (counts[sub.topic] ?? 0) + 1;
    // the timestamp is a BigInt of ns: written as an exact JSON integer
    process.stdout.write(`{"topic":${JSON.stringify(sub.topic)},"receive_time_ns":${timestamp.toString()},` +
      `"schema":${JSON.stringify(sub.schema)},"message":${JSON.stringify(message)}}\n`);
  });
}

main();
