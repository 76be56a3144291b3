"""A capsubot-server for the Python-driven tests: the real binary on a free port with a fresh
SQLite database, stopped (SIGTERM, graceful) when the block ends."""
import contextlib
import os
import subprocess
import tempfile
import time


@contextlib.contextmanager
def running(server_bin, *args, workers=2):
    """Yields the server's address, `host:port`; `args` are more server flags."""
    tmp = tempfile.mkdtemp(prefix="capsubot-test-")
    addr_file = os.path.join(tmp, "addr")
    server = subprocess.Popen(
        [server_bin, "--listen", "127.0.0.1:0", "--database", f"sqlite://{tmp}/t.db",
         "--workers", str(workers), "--addr-file", addr_file, *args],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(500):
            if os.path.exists(addr_file) and open(addr_file).read():
                break
            if server.poll() is not None:
                raise RuntimeError(f"capsubot-server exited with {server.returncode}")
            time.sleep(0.02)
        else:
            raise RuntimeError("capsubot-server did not start within 10 s")
        yield open(addr_file).read().strip()
    finally:
        server.terminate()
        server.wait(timeout=30)
