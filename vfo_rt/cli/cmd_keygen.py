"""`vfo-rt keygen`: make a MAVLink 2 signing key file for `vfo-rt run --signing-key`."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from vfo_rt.mavlink.signing import KEY_LEN, key_from_passphrase, write_key


def cmd_keygen(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if path.exists() and not args.force:
        print(f"vfo-rt keygen: {path} exists (use --force to replace it)", file=sys.stderr)
        return 2
    key = key_from_passphrase(args.passphrase) if args.passphrase else os.urandom(KEY_LEN)
    write_key(path, key)
    print(f"wrote {path} (mode 600). Ground stations need the same key"
          + (": in MAVProxy, `signing setup <passphrase>`." if args.passphrase else "."))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keygen", help="make a MAVLink 2 signing key file",
                       description="Write a 32-byte MAVLink 2 signing key as hex (mode 600).")
    p.add_argument("file", help="key file to write")
    p.add_argument("--passphrase", help="derive the key as SHA-256 of this passphrase "
                                        "(MAVProxy's `signing setup` does the same)")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.set_defaults(func=cmd_keygen)
