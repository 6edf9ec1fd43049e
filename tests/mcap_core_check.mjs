// Read an MCAP file with @mcap/core (TypeScript, as Foxglove does), every CRC checked:
// the stream reader validates chunk CRCs, the indexed reader (complete files) the summary.
// Prints {"topics": {topic: count}, "messages": n, "complete": bool} as JSON.
// Usage: NODE_PATH=.../node_modules node tests/mcap_core_check.mjs FILE.mcap
import { createRequire } from "node:module";
import { readFileSync } from "node:fs";
const require = createRequire(process.env.NODE_PATH + "/");
const { McapStreamReader, McapIndexedReader } = require("@mcap/core");
const lz4 = require("lz4js");

const decompressHandlers = {
  lz4: (buf, size) => lz4.decompress(buf, Number(size)),
};
const bytes = readFileSync(process.argv[2]);
const reader = new McapStreamReader({ validateCrcs: true, decompressHandlers });
reader.append(bytes);
const channels = new Map();
const topics = {};
let messages = 0;
let complete = false;
for (let rec; (rec = reader.nextRecord()); ) {
  if (rec.type === "Channel") channels.set(rec.id, rec.topic);
  if (rec.type === "Message") {
    const t = channels.get(rec.channelId);
    topics[t] = (topics[t] ?? 0) + 1;
    messages++;
  }
  if (rec.type === "Footer") complete = true;
}
if (complete) {
  const readable = {
    size: async () => BigInt(bytes.length),
    read: async (offset, length) => bytes.subarray(Number(offset), Number(offset + length)),
  };
  const indexed = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  let n = 0;
  for await (const _ of indexed.readMessages({ validateCrcs: true })) n++;
  if (n !== messages) throw new Error(`indexed reader: ${n} messages, stream reader ${messages}`);
}
console.log(JSON.stringify({ topics, messages, complete }));
