"""Independent comparison of MCAP outputs: does the union of the PART files hold exactly the
messages of WHOLE (topic, log time, publish time, bytes)?

usage: compare_mcap.py WHOLE.mcap PART.mcap...
Prints {"whole": n, "joined": n, "missing": [...], "extra": [...], "differing": {topic: n},
"duplicates": n, "equal": bool}; the lists hold up to 10 (topic, log_time) pairs.
"""
import json
import sys
from collections import Counter

from mcap.reader import make_reader


def messages(path):
    out = {}
    dup = 0
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=True):
            key = (ch.topic, m.log_time)
            dup += key in out
            out[key] = (m.publish_time, bytes(m.data))
    return out, dup


def main():
    whole, dup = messages(sys.argv[1])
    joined = {}
    for p in sys.argv[2:]:
        part, d = messages(p)
        dup += d + len(set(part) & set(joined))
        joined.update(part)
    missing = sorted(set(whole) - set(joined))
    extra = sorted(set(joined) - set(whole))
    differing = Counter(k[0] for k in whole if k in joined and whole[k] != joined[k])
    print(json.dumps({
        "whole": len(whole),
        "joined": len(joined),
        "missing": missing[:10],
        "extra": extra[:10],
        "differing": dict(differing),
        "duplicates": dup,
        "equal": not missing and not extra and not differing and dup == 0,
    }))


if __name__ == "__main__":
    main()
