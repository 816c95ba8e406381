"""Print the fused positions of a running cofuse pipeline (schema: docs/wire.md, Estimate).

Needs only a Zenoh client and a msgpack decoder, no cofuse:
    python examples/consumer.py --connect tcp/127.0.0.1:7447 --site demo-2d
On a locked-down router (docs/security.md), with the consumer's login from `cofuse certs`:
    python examples/consumer.py --config secrets/zenoh/consumer.json5 --site demo-2d
"""

import argparse
import json
import queue
import sys
import time

import msgspec  # any msgpack decoder does: msgpack.unpackb(payload) gives the same dict
import zenoh

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="Zenoh router endpoint")
parser.add_argument("--site", default="demo-2d", help="site name, as in the site file")
parser.add_argument("--config", help="a Zenoh JSON5 configuration to use instead of --connect "
                                       "(TLS, user and password), e.g. consumer.json5")
parser.add_argument("--duration", type=float, help="stop after this many seconds")
args = parser.parse_args()

if args.config is not None:
    config = zenoh.Config.from_file(args.config)
else:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([args.connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(config) as session:
    inbox: queue.Queue = queue.Queue()  # the callback only hands samples over; work is below
    session.declare_subscriber(f"cofuse/{args.site}/estimate/*", inbox.put)
    stop = None if args.duration is None else time.monotonic() + args.duration
    try:
        while stop is None or time.monotonic() < stop:
            try:
                sample = inbox.get(timeout=None if stop is None else max(0.0, stop - time.monotonic()))
                estimate = msgspec.msgpack.decode(sample.payload.to_bytes())  # a plain dict
                nodes = " ".join(f"{name}=({', '.join(f'{c:.2f}' for c in xyz)})"
                                 for name, xyz in zip(estimate["node"], estimate["node_position"]))
                host = ", ".join(f"{c:.2f}" for c in estimate["position"])
            except queue.Empty:
                break
            except (msgspec.DecodeError, KeyError, TypeError, ValueError) as exc:
                print(f"skipped a malformed estimate: {exc!r}", file=sys.stderr)
                continue
            print(f"{estimate['t_ns']} {estimate['formation']} host=({host}) {nodes}", flush=True)
    except KeyboardInterrupt:
        pass
