#!/usr/bin/env python3
"""Reads an MCAP file with the official reader (`mcap` on PyPI): the oracle of launch's export test.

Run with the venv that .ci/run makes (target/oracle-venv/bin/python). Prints one JSON
object: per channel its schema's name and encoding, its message encoding, its message
count, the keys its messages use that its JSON schema does not declare (there must be
none), and its first and last messages decoded (JSON), with their log and publish times;
and the file's statistics record's message count.
"""

import argparse
import json
import sys

from mcap.reader import make_reader


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    a = ap.parse_args()
    channels = {}
    with open(a.file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            c = channels.get(channel.topic)
            if c is None:
                declared = json.loads(schema.data)
                c = channels[channel.topic] = {
                    "schema": schema.name,
                    "schema_encoding": schema.encoding,
                    "message_encoding": channel.message_encoding,
                    "count": 0,
                    "undeclared": [],
                    "properties": sorted(declared.get("properties", {})),
                    "_declared": set(declared.get("properties", {})),
                }
            value = json.loads(message.data)
            for key in value:
                if key not in c["_declared"] and key not in c["undeclared"]:
                    c["undeclared"].append(key)
            entry = {"log_time": message.log_time, "publish_time": message.publish_time,
                     "sequence": message.sequence, "message": value}
            if c["count"] == 0:
                c["first"] = entry
            c["last"] = entry
            c["count"] += 1
    for c in channels.values():
        del c["_declared"]
    stats = summary.statistics if summary is not None else None
    out = {
        "channels": channels,
        "statistics_messages": stats.message_count if stats is not None else None,
        "chunks": len(summary.chunk_indexes) if summary is not None else None,
        "compression": sorted({ci.compression for ci in summary.chunk_indexes}) if summary else [],
    }
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
