// Reads MCAP files with the reference TypeScript readers, the ones Foxglove and Lichtblick use,
// and prints one JSON line per file (tests/test_mcap_ts.py compares it with testudo's reader).
//
//   node read.mjs indexed FILE...  McapIndexedReader (@mcap/nodejs FileHandleReadable): the
//                                  summary's statistics and chunk indexes, then every message
//   node read.mjs stream FILE...   McapStreamReader with validateCrcs: every record in file
//                                  order, up to the end or to the first record it cannot read
//
// Per channel: the message count, the steps (the "step" field of each json message) and a digest
// of the messages (sha256 over the sorted "logTime sequence sha256(data)" lines), so that two
// readers that return the same messages in another order give the same digest.
import { createHash } from "node:crypto";
import { open, readFile } from "node:fs/promises";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";

const decompressHandlers = await loadDecompressHandlers();
const decoder = new TextDecoder();

class Channels {
  constructor() {
    this.topics = new Map(); // channel id -> topic
    this.lines = new Map(); // topic -> ["logTime sequence sha", ...]
    this.steps = new Map(); // topic -> [step, ...]
  }

  channel(record) {
    this.topics.set(record.id, record.topic);
  }

  message(record) {
    const topic = this.topics.get(record.channelId);
    if (topic === undefined) {
      throw new Error(`message on unknown channel ${record.channelId}`);
    }
    if (!this.lines.has(topic)) {
      this.lines.set(topic, []);
      this.steps.set(topic, []);
    }
    const sha = createHash("sha256").update(record.data).digest("hex");
    this.lines.get(topic).push(`${record.logTime} ${record.sequence} ${sha}`);
    const step = JSON.parse(decoder.decode(record.data)).step;
    this.steps.get(topic).push(typeof step === "number" ? step : null);
  }

  summary() {
    const out = {};
    for (const [topic, lines] of this.lines) {
      const digest = createHash("sha256").update(lines.sort().join("\n")).digest("hex");
      out[topic] = { count: lines.length, steps: this.steps.get(topic), digest };
    }
    return out;
  }
}

async function indexed(path) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers,
    });
    const seen = new Channels();
    for (const ch of reader.channelsById.values()) {
      seen.channel(ch);
    }
    for await (const msg of reader.readMessages({ validateCrcs: true })) {
      seen.message(msg);
    }
    const stats = reader.statistics;
    const statistics =
      stats === undefined
        ? null
        : {
            messageCount: Number(stats.messageCount),
            chunkCount: stats.chunkCount,
            channels: Object.fromEntries(
              [...stats.channelMessageCounts].map(([id, n]) => [
                reader.channelsById.get(id).topic,
                Number(n),
              ]),
            ),
          };
    const metadata = [];
    for await (const m of reader.readMetadata()) {
      metadata.push(m.name);
    }
    return {
      path,
      ok: true,
      chunks: reader.chunkIndexes.length,
      withMessageIndexes: reader.chunkIndexes.filter((c) => c.messageIndexOffsets.size > 0).length,
      statistics,
      metadata,
      channels: seen.summary(),
    };
  } catch (err) {
    return { path, ok: false, error: String(err?.message ?? err) };
  } finally {
    await handle.close();
  }
}

async function stream(path) {
  const reader = new McapStreamReader({ validateCrcs: true, decompressHandlers });
  const seen = new Channels();
  const metadata = [];
  let error = null;
  let records = 0;
  reader.append(await readFile(path));
  try {
    for (let rec; (rec = reader.nextRecord()); ) {
      records += 1;
      if (rec.type === "Channel") {
        seen.channel(rec);
      } else if (rec.type === "Message") {
        seen.message(rec);
      } else if (rec.type === "Metadata") {
        metadata.push(rec.name);
      }
    }
  } catch (err) {
    error = String(err?.message ?? err);
  }
  return {
    path,
    ok: error === null,
    done: reader.done(),
    error,
    records,
    bytesRemaining: reader.bytesRemaining(),
    metadata,
    channels: seen.summary(),
  };
}

const [mode, ...paths] = process.argv.slice(2);
const read = { indexed, stream }[mode];
if (read === undefined || paths.length === 0) {
  console.error("usage: node read.mjs indexed|stream FILE...");
  process.exit(2);
}
for (const path of paths) {
  console.log(JSON.stringify(await read(path)));
}
