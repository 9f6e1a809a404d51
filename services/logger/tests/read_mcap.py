#!/usr/bin/env python3
"""Independent reader for the logger tests: the Python `mcap` package (no Rust involved).

    read_mcap.py FILE [FILE ...]

Prints one JSON object: per file, the messages per topic (all, and those published by the test
tools, PublisherId role 8), the schema and message encodings, how many messages disagree with
"log time = publish time = header.publish_time_ns", the last /apf/logger_stats record, the
summary's message count when the file is complete, and the error that ended reading early
(a truncated tail) if any.
"""

import json
import sys

from mcap.reader import NonSeekingReader, make_reader

TOOL_ROLE = 8


def read(path):
    out = {
        "path": path,
        "counts": {},
        "tool_counts": {},
        "schema_encodings": {},
        "message_encodings": {},
        "time_mismatches": 0,
        "last_stats": None,
        "error": None,
        "summary_messages": None,
    }
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
            if summary is not None and summary.statistics is not None:
                out["summary_messages"] = summary.statistics.message_count
        except Exception as e:  # a killed logger's file has no summary
            out["summary_error"] = f"{type(e).__name__}: {e}"
    with open(path, "rb") as f:
        try:
            # File order, not log-time order: the latter buffers everything first and a
            # truncated tail would then hide every message before it.
            reader = NonSeekingReader(f)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                t = channel.topic
                out["counts"][t] = out["counts"].get(t, 0) + 1
                out["schema_encodings"][t] = schema.encoding if schema else None
                out["message_encodings"][t] = channel.message_encoding
                data = json.loads(message.data)
                if t == "/apf/logger_stats":
                    out["last_stats"] = data
                    continue
                h = data["header"]
                if not (message.log_time == message.publish_time == h["publish_time_ns"]):
                    out["time_mismatches"] += 1
                if h["publisher"] >> 16 == TOOL_ROLE:
                    out["tool_counts"][t] = out["tool_counts"].get(t, 0) + 1
        except Exception as e:
            out["error"] = f"{type(e).__name__}: {e}"
    return out


if __name__ == "__main__":
    print(json.dumps({"files": [read(p) for p in sys.argv[1:]]}))
