"""``python -m torchrl_cdp.serve --policy PATH``: serve an exported policy until SIGINT / SIGTERM.

Prints one line ``torchrl_cdp.serve: listening on ws://HOST:PORT`` on stdout once it accepts
connections (``--port 0`` picks a free port; scripts read it from that line).
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
import time

from .server import (DEFAULT_HOST, DEFAULT_MAX_BATCH, DEFAULT_MAX_CONNECTIONS, DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_PORT,
                     TOKEN_ENV, PolicyServer, ServeConfigError, check_bind_address)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_cdp.serve",
        description="Serve an exported torchrl_cdp policy over websockets until SIGINT / SIGTERM "
                    "(protocol: torchrl_cdp/serve/PROTOCOL.md).")
    parser.add_argument("--policy", required=True, help="file written by torchrl_cdp.export.export_policy")
    parser.add_argument("--host", default=DEFAULT_HOST, help="address to bind (default %(default)s; "
                        "any non-loopback address requires --token)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (default %(default)s; 0 picks a free one)")
    parser.add_argument("--token", default=None, help=f"shared secret clients must send (default: ${TOKEN_ENV})")
    parser.add_argument("--max-batch", type=int, default=DEFAULT_MAX_BATCH,
                        help="most actions per policy call and per request (default %(default)s)")
    parser.add_argument("--max-message-bytes", type=int, default=DEFAULT_MAX_MESSAGE_BYTES,
                        help="largest request answered (default %(default)s)")
    parser.add_argument("--max-connections", type=int, default=DEFAULT_MAX_CONNECTIONS,
                        help="most open connections; more are answered HTTP 503 (default %(default)s, lowered to "
                             "what ulimit -n leaves)")
    parser.add_argument("--batch-window-ms", type=float, default=2.0,
                        help="how long a request may wait for recently answered clients to share its batch "
                             "(default %(default)s)")
    parser.add_argument("--deterministic", action="store_true",
                        help="start the solver from the zero latent unless a request asks otherwise")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile a diffusion policy's sampler before listening (tens of seconds once; "
                             "then each call is faster, the same actions to float rounding)")
    parser.add_argument("--device", default="cpu", help="torch device of the policy (default %(default)s)")
    parser.add_argument("--num-threads", type=int, default=None,
                        help="torch.set_num_threads (default: torch's; 1 suits small policies on busy CPUs)")
    parser.add_argument("--log-every", type=float, default=30.0, help="seconds between latency log lines (0: off)")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = parser.parse_args(argv)
    args.token = args.token or os.environ.get(TOKEN_ENV) or None
    try:  # before loading anything: a refused address fails fast
        check_bind_address(args.host, args.token)
    except ServeConfigError as err:
        parser.error(str(err))
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    import torch

    from ..checkpoint import CheckpointError
    from ..export import load_policy

    if args.num_threads:
        torch.set_num_threads(args.num_threads)
    try:
        policy = load_policy(args.policy, device=args.device)
        if args.compile:
            started = time.perf_counter()
            policy.compile_sampler()
            log = logging.getLogger("torchrl_cdp.serve")
            if policy.sampler_compiled:
                log.info("sampler compiled in %.1f s", time.perf_counter() - started)
            else:
                log.info("--compile: a %s policy has no sampler to compile; serving it as it is", policy.kind)
        server = PolicyServer(policy, host=args.host, port=args.port, token=args.token, max_batch=args.max_batch,
                              max_message_bytes=args.max_message_bytes, max_connections=args.max_connections,
                              batch_window_ms=args.batch_window_ms,
                              deterministic=True if args.deterministic else None, log_every_s=args.log_every)
    except (CheckpointError, ServeConfigError) as err:
        print(f"torchrl_cdp.serve: {err}", file=sys.stderr)
        return 2

    async def run() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, server.request_stop)
        task = asyncio.create_task(server.serve())
        while server.port is None and not task.done():
            await asyncio.sleep(0.01)
        if server.port is not None:
            print(f"torchrl_cdp.serve: listening on {server.url}", flush=True)
        await task

    try:
        asyncio.run(run())
    except OSError as err:  # address in use, permission denied
        print(f"torchrl_cdp.serve: cannot listen on {args.host}:{args.port}: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
