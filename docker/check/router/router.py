"""A stand-in for the eclipse/zenoh router image where no registry can be reached.

A zenoh-python session opened in router mode routes for real, with the same JSON5
config (listen endpoints, user/password, access control, TLS) the real router reads,
and zenohd's ``--cfg KEY:VALUE`` overrides (a JSON5 value at a config path, applied
after the file, e.g. ``--cfg 'listen/endpoints:["tls/0.0.0.0:7447"]'``). It does not
load router plugins, so the REST API (port 8000) is absent.

    python router.py -c /etc/zenoh/router.json5 [--cfg KEY:VALUE ...]
"""

import argparse
import json
import signal
import sys
import threading

import zenoh

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("-c", "--config", required=True, help="the router's JSON5 config")
parser.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", help="as zenohd's --cfg")
args = parser.parse_args()
config = zenoh.Config.from_file(args.config)
for item in args.cfg:
    key, sep, value = item.partition(":")
    if not sep or not key:
        sys.exit(f"--cfg {item!r}: expected KEY:VALUE, e.g. 'listen/endpoints:[\"tls/0.0.0.0:7447\"]'")
    try:
        config.insert_json5(key, value)
    except Exception as exc:  # zenoh names the key or the value it cannot take
        sys.exit(f"--cfg {item!r}: {exc}")
config.insert_json5("mode", json.dumps("router"))
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
signal.signal(signal.SIGINT, lambda *_: stop.set())
with zenoh.open(config) as session:
    print(f"zenoh router stand-in {session.zid()} on {config.get_json('listen/endpoints')}", flush=True)
    stop.wait()
