"""CURVE keys for TCP endpoints (authenticated remote clients)."""
from __future__ import annotations

import json

from gateway.curve import init_keys

from ..command import arg, command, verb_help

verb_help("keys", "CURVE keys for TCP endpoints (authenticated remote clients)")


@command("keys init", "make the gateway's key pair, a client's, and the allowed-clients directory",
         arg("--dir", default=None, help="key directory (default $HIL_KEYS or ~/.config/hil/keys)"),
         arg("--client", action="append", default=[], metavar="NAME",
             help="a client key pair NAME (repeatable; default one named 'client')"),
         arg("--force", action="store_true", help="replace existing keys (locks out clients that know the old ones)"),
         arg("--json", action="store_true"))
def init(args) -> int:
    res = init_keys(args.dir, tuple(args.client) or ("client",), args.force)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    d = res["directory"]
    print(f"keys in {d} (mode 0700){' (the existing gateway keys were kept; --force replaces them)' if res['gateway_kept'] else ''}")
    print(f"  gateway: {d}/gateway.key_secret (secret), public key {res['gateway_public_key']}")
    for name, key in res["clients"].items():
        print(f"  client {name}: {d}/{name}.key_secret (secret; give it to that client), public key {key}, allowed in {res['clients_dir']}")
    print("In the rig file's [gateway] table (TCP endpoints are served only with CURVE):")
    print(f'  curve_public_key = "{res["gateway_public_key"]}"')
    if args.dir:
        print(f'  curve_secret_file = "{d}/gateway.key_secret"\n  curve_clients_dir = "{res["clients_dir"]}"')
        print(f'  client_secret_file = "{d}/client.key_secret"    # on the client\'s machine: its own key')
    return 0
