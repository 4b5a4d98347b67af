"""Copies an MCAP log without some topics, with the mcap package alone (schemas, channels and
messages as they are): a log as a recorder that never subscribed to those topics writes it.

usage: drop_topics.py IN.mcap OUT.mcap TOPIC...
Prints {"kept": N, "dropped": M} (message counts).
"""
import json
import sys

from mcap.reader import make_reader
from mcap.writer import Writer


def main():
    src, dst, drop = sys.argv[1], sys.argv[2], set(sys.argv[3:])
    kept = dropped = 0
    schemas, channels = {}, {}
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g)
        w.start(profile="ros2", library="drop_topics.py")
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            if channel.topic in drop:
                dropped += 1
                continue
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schemas.get(schema.id, 0) if schema is not None else 0,
                    dict(channel.metadata),
                )
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            kept += 1
        w.finish()
    json.dump({"kept": kept, "dropped": dropped}, sys.stdout)


if __name__ == "__main__":
    main()
