"""A TCP relay that holds every chunk ``delay`` seconds each way: link latency where the kernel has no
netem qdisc (tests/deploy/test_two_hosts.py). Order and bytes are kept; throughput is not limited.

    python tests/deploy/relay.py LISTEN_HOST LISTEN_PORT TARGET_HOST TARGET_PORT DELAY_S
"""

from __future__ import annotations

import asyncio
import sys


async def pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float) -> None:
    """Read chunks as they come; write each one ``delay`` s after it was read, in order."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

    async def send() -> None:
        while True:
            due, chunk = await queue.get()
            if not chunk:
                break
            await asyncio.sleep(max(0.0, due - loop.time()))
            writer.write(chunk)
            await writer.drain()
        writer.close()

    sender = asyncio.create_task(send())
    try:
        while chunk := await reader.read(65536):
            queue.put_nowait((loop.time() + delay, chunk))
    except ConnectionError:
        pass
    queue.put_nowait((0.0, b""))
    try:
        await sender
    except ConnectionError:
        pass


async def main(listen_host: str, listen_port: int, target_host: str, target_port: int, delay: float) -> None:
    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection(target_host, target_port)
        except OSError:
            writer.close()
            return
        await asyncio.gather(pump(reader, up_w, delay), pump(up_r, writer, delay), return_exceptions=True)

    server = await asyncio.start_server(handle, listen_host, listen_port)
    print("relaying", flush=True)
    async with server:
        await server.serve_forever()


if __name__ == "__main__":
    h, p, th, tp, d = sys.argv[1:6]
    asyncio.run(main(h, int(p), th, int(tp), float(d)))
