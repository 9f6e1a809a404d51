// Joins a Foxglove WebSocket live view with the published client library, as Lichtblick and
// PlotJuggler's Foxglove-bridge plugin do, and prints what it saw as one JSON object.
//
// Usage: node check.mjs URL SECONDS [SUBPROTOCOL]
//   SUBPROTOCOL defaults to the library's own, FoxgloveClient.SUPPORTED_SUBPROTOCOL
//   ("foxglove.websocket.v1").
// It subscribes to every advertised channel, decodes each message as JSON and validates it
// against its channel's JSON schema (Ajv). Output, on stdout:
//   {"protocol": <the subprotocol the server chose>, "serverName": ...,
//    "channels": [{topic, encoding, schemaName, schemaEncoding}],
//    "counts": {topic: n}, "invalid": {topic: n}, "examples": {topic: first message},
//    "errors": [strings], "refused": <HTTP status when the upgrade was refused, else null>}
// Exit status 0 when it ran to the end (the caller judges the result), 2 on bad usage.
// The package is CommonJS whose names Node cannot list for a named ESM import.
import wsProtocol from "@foxglove/ws-protocol";
import Ajv from "ajv";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const [url, secondsArg, protocolArg] = process.argv.slice(2);
const seconds = Number(secondsArg);
if (!url || !(seconds > 0)) {
  console.error("usage: node check.mjs URL SECONDS [SUBPROTOCOL]");
  process.exit(2);
}
const protocol = protocolArg ?? FoxgloveClient.SUPPORTED_SUBPROTOCOL;

const seen = {
  offered: protocol,
  protocol: null,
  serverName: null,
  channels: [],
  counts: {},
  invalid: {},
  examples: {},
  errors: [],
  refused: null,
};
const ajv = new Ajv({ strict: false, allErrors: true });
const bySubscription = new Map();
const decoder = new TextDecoder();

const ws = new WebSocket(url, [protocol]);
ws.on("unexpected-response", (_req, res) => {
  seen.refused = res.statusCode;
  finish();
});
const client = new FoxgloveClient({ ws });

client.on("open", () => {
  seen.protocol = ws.protocol;
});
client.on("error", (e) => seen.errors.push(String(e?.message ?? e)));
client.on("serverInfo", (info) => {
  seen.serverName = info.name;
});
client.on("advertise", (channels) => {
  for (const ch of channels) {
    seen.channels.push({
      topic: ch.topic,
      encoding: ch.encoding,
      schemaName: ch.schemaName,
      schemaEncoding: ch.schemaEncoding ?? null,
    });
    let validate = null;
    try {
      validate = ajv.compile(JSON.parse(ch.schema));
    } catch (e) {
      seen.errors.push(`${ch.topic}: schema does not compile: ${e.message}`);
    }
    seen.counts[ch.topic] = 0;
    seen.invalid[ch.topic] = 0;
    bySubscription.set(client.subscribe(ch.id), { topic: ch.topic, validate });
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const sub = bySubscription.get(subscriptionId);
  if (!sub) {
    seen.errors.push(`message for unknown subscription ${subscriptionId}`);
    return;
  }
  seen.counts[sub.topic] += 1;
  let value;
  try {
    value = JSON.parse(decoder.decode(data));
  } catch (e) {
    seen.invalid[sub.topic] += 1;
    return;
  }
  if (!sub.validate || !sub.validate(value)) {
    seen.invalid[sub.topic] += 1;
    if (sub.validate && seen.invalid[sub.topic] === 1) {
      seen.errors.push(`${sub.topic}: ${ajv.errorsText(sub.validate.errors)}`);
    }
    return;
  }
  if (!(sub.topic in seen.examples)) seen.examples[sub.topic] = value;
});

let done = false;
function finish() {
  if (done) return;
  done = true;
  process.stdout.write(JSON.stringify(seen) + "\n");
  // A closing handshake, so the server sees a client leave, not a reset connection.
  try {
    ws.close(1000);
  } catch {
    // never opened
  }
  setTimeout(() => process.exit(0), 300);
}
client.on("close", () => {
  if (seen.protocol === null && seen.refused === null) seen.errors.push("closed before open");
  finish();
});
setTimeout(finish, seconds * 1000);
