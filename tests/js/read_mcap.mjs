// Read a recording the way Foxglove's web app does: @mcap/core's indexed reader with @mcap/support's decompressors,
// every message decoded by its channel's encoding (JSON.parse; protobufjs from the schema's FileDescriptorSet, as
// Foxglove's mcap-support does). Prints one JSON object: {"messages": N, "decoded": N, "topics": {topic: count},
// "errors": [...]}; exits 1 if the file cannot be read.
// usage: node tests/js/read_mcap.mjs FILE.mcap
import { open } from "node:fs/promises";

import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers, protobufFromBinaryDescriptor } from "@mcap/support";

const path = process.argv[2];
const handle = await open(path, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, size) => {
    const buf = new Uint8Array(Number(size));
    const { bytesRead } = await handle.read(buf, 0, Number(size), Number(offset));
    return buf.subarray(0, bytesRead);
  },
};

const out = { messages: 0, decoded: 0, topics: {}, errors: [] };
try {
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });
  const decoders = new Map(); // channel id -> (bytes) => object
  for (const [id, ch] of reader.channelsById) {
    const schema = reader.schemasById.get(ch.schemaId);
    try {
      if (ch.messageEncoding === "json") {
        const text = new TextDecoder();
        decoders.set(id, (data) => JSON.parse(text.decode(data)));
      } else if (ch.messageEncoding === "protobuf" && schema?.encoding === "protobuf") {
        const type = protobufFromBinaryDescriptor(schema.data).lookupType(schema.name);
        decoders.set(id, (data) => type.toObject(type.decode(data), { defaults: true }));
      } else {
        out.errors.push(`${ch.topic}: no decoder for ${ch.messageEncoding} / ${schema?.encoding}`);
      }
    } catch (e) {
      out.errors.push(`${ch.topic}: schema ${schema?.name}: ${e.message}`);
    }
  }
  for await (const msg of reader.readMessages()) {
    const topic = reader.channelsById.get(msg.channelId).topic;
    out.messages += 1;
    out.topics[topic] = (out.topics[topic] ?? 0) + 1;
    const decode = decoders.get(msg.channelId);
    if (decode === undefined) continue;
    try {
      decode(msg.data);
      out.decoded += 1;
    } catch (e) {
      if (out.errors.length < 20) out.errors.push(`${topic} at ${msg.logTime}: ${e.message}`);
    }
  }
} catch (e) {
  console.error(`${path}: ${e.message}`);
  process.exit(1);
} finally {
  await handle.close();
}
console.log(JSON.stringify(out));
