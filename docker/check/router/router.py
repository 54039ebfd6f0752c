"""A stand-in for the eclipse/zenoh router image where no registry can be reached.

A zenoh-python session opened in router mode routes for real, with the same JSON5
config (listen endpoints, user/password, access control, TLS) the real router reads.
It does not load router plugins, so the REST API (port 8000) is absent.

    python router.py -c /etc/zenoh/router.json5
"""

import argparse
import json
import signal
import threading

import zenoh

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("-c", "--config", required=True, help="the router's JSON5 config")
args = parser.parse_args()
config = zenoh.Config.from_file(args.config)
config.insert_json5("mode", json.dumps("router"))
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
signal.signal(signal.SIGINT, lambda *_: stop.set())
with zenoh.open(config) as session:
    print(f"zenoh router stand-in {session.zid()} on {config.get_json('listen/endpoints')}", flush=True)
    stop.wait()
