"""Reaching a dask scheduler given by --scheduler, before the store is touched."""
from __future__ import annotations

from v360.errors import ConfigError

SCHEDULER_TIMEOUT_S = 30


def check_scheduler(address: str, timeout_s: float = SCHEDULER_TIMEOUT_S) -> None:
    """Reach the dask scheduler at `address` (a TCP connection, within `timeout_s`), or raise
    ConfigError naming it: a bad address, a closed port, an unreachable or unknown host."""
    import socket

    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in ("tcp", "tls"):
        return  # other transports (inproc, ucx) are left to dask
    host, colon, port = rest.rstrip("/").rpartition(":")
    host = host.strip("[]")
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--scheduler {address}: not an address of the form tcp://HOST:PORT")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except socket.timeout:
        raise ConfigError(f"--scheduler {address}: no answer within {timeout_s:.0f} s (is the scheduler running, "
                          "and the host reachable?)") from None
    except socket.gaierror as e:
        raise ConfigError(f"--scheduler {address}: unknown host {host!r} ({e.strerror or e})") from None
    except OSError as e:
        raise ConfigError(f"--scheduler {address}: cannot connect ({e.strerror or e})") from None
    # Something listens there: is it a dask scheduler? (another server's bytes read as a dask frame
    # header once asked numpy for exabytes)
    import asyncio

    async def identity() -> dict:
        from distributed.comm import connect

        comm = await connect(address, timeout=timeout_s)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await asyncio.wait_for(comm.read(), timeout_s)
        finally:
            await comm.close()

    try:
        reply = asyncio.run(identity())
        if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
            raise ValueError(f"it answered as {reply.get('type') if isinstance(reply, dict) else type(reply).__name__}")
    except Exception as e:  # noqa: BLE001 - whatever dask raises for a peer that is not a scheduler
        what = str(e).splitlines()[0][:200] if str(e) else ""
        raise ConfigError(f"--scheduler {address}: not a dask scheduler, or it did not answer within "
                          f"{timeout_s:.0f} s ({type(e).__name__}{': ' + what if what else ''})") from None
