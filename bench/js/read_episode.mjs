// Reads an episode with Foxglove's own MCAP reader (@mcap/core) and decodes every protobuf message with protobufjs
// from the schemas the file carries, as the Foxglove app does. Prints one JSON line per channel.
//   node read_episode.mjs EPISODE.mcap       (NODE_PATH: a folder with @mcap/core, protobufjs, @foxglove/wasm-zstd)
import { open } from "node:fs/promises";
import { createRequire } from "node:module";
const require = createRequire(import.meta.url);
const { McapIndexedReader } = require("@mcap/core");
const protobuf = require("protobufjs");
require("protobufjs/ext/descriptor");
const zstd = require("@foxglove/wasm-zstd");

const file = await open(process.argv[2], "r");
const size = (await file.stat()).size;
const readable = {
  size: async () => BigInt(size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await file.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
await zstd.isLoaded;
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, n) => zstd.decompress(data, Number(n)) },
});
const types = new Map();
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  if (schema && schema.encoding === "protobuf") {
    const set = protobuf.descriptor.FileDescriptorSet.decode(schema.data);
    types.set(id, protobuf.Root.fromDescriptor(set).lookupType(schema.name));
  }
}
// An IDR (h264) or IRAP (h265) access unit that carries its sequence parameter set before the first slice, as
// Foxglove needs to start decoding there.
function keyframeWithParameters(d, format) {
  let sps = false;
  for (let i = 0; i + 3 < d.length; i++) {
    if (d[i] !== 0 || d[i + 1] !== 0 || d[i + 2] !== 1) continue;
    const t = format === "h264" ? d[i + 3] & 0x1f : (d[i + 3] >> 1) & 0x3f;
    if (format === "h264" ? t === 7 : t === 33) sps = true;
    if (format === "h264" ? t >= 1 && t <= 5 : t < 32) return sps && (format === "h264" ? t === 5 : t >= 16 && t <= 23);
  }
  return false;
}
const stats = new Map();
for await (const m of reader.readMessages()) {
  const ch = reader.channelsById.get(m.channelId);
  const schema = reader.schemasById.get(ch.schemaId);
  const s = stats.get(ch.topic) ?? { topic: ch.topic, schema: schema?.name, messages: 0, decoded: 0, keyframes: 0 };
  s.messages += 1;
  const type = types.get(m.channelId);
  let msg;
  if (type) { msg = type.decode(m.data); s.decoded += 1; }
  else if (ch.messageEncoding === "json") { msg = JSON.parse(new TextDecoder().decode(m.data)); s.decoded += 1; }
  if (schema?.name === "foxglove.CompressedVideo") {
    s.format = msg.format;
    const d = msg.data;
    if (msg.format === "h264" || msg.format === "h265") {
      s.annexB = (s.annexB ?? true) && d[0] === 0 && d[1] === 0 && d[2] === 0 && d[3] === 1;
      if (keyframeWithParameters(d, msg.format)) s.keyframes += 1;
    } else if (msg.format === "av1") {
      s.annexB = true;   // low-overhead OBUs; a keyframe's temporal unit opens with its sequence header
      if (((d[0] >> 3) & 0xf) === 1) s.keyframes += 1;
    } else if (msg.format === "vp9") {
      s.annexB = true;   // an uncompressed header: frame marker, profile, show_existing_frame, frame_type 0 = key
      const profile = ((d[0] >> 5) & 1) | (((d[0] >> 4) & 1) << 1), at = profile === 3 ? 3 : 4;
      if ((d[0] >> 6) === 2 && !((d[0] >> at) & 1) && !((d[0] >> (at - 1)) & 1)) s.keyframes += 1;
    }
  }
  if (schema?.name === "msbot.CompressedDepth") { s.format = msg.format; s.size = `${msg.width}x${msg.height}`; }
  stats.set(ch.topic, s);
}
for (const s of stats.values()) console.log(JSON.stringify(s));
await file.close();
