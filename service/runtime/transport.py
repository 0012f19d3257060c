"""Messages between the API process and its workers over a ``multiprocessing`` pipe.

Pickle protocol 5 with out-of-band buffers: a message's numpy arrays are not
copied into the pickle stream but sent as separate raw frames and received
straight into fresh writable buffers, so crossing the process boundary costs
one memcpy per array and no per-pixel Python work. Only objects this code
base built travel this way (never client bytes as pickles).
"""

from __future__ import annotations

import pickle
import struct
from multiprocessing.connection import Connection
from typing import Any

_HEAD = struct.Struct("<I")  # number of out-of-band buffers
_SIZE = struct.Struct("<Q")


def send_msg(conn: Connection, obj: Any) -> None:
    """Send ``obj``; array data travels as separate frames (no copy into the pickle)."""
    buffers: list[pickle.PickleBuffer] = []
    body = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    raws = [b.raw() for b in buffers]
    sizes = b"".join(_SIZE.pack(r.nbytes) for r in raws)
    conn.send_bytes(_HEAD.pack(len(raws)) + sizes + body)
    for r in raws:
        conn.send_bytes(r)


def recv_msg(conn: Connection) -> Any:
    """Receive one message sent by :func:`send_msg`; arrays come back writable."""
    head = conn.recv_bytes()
    (n,) = _HEAD.unpack_from(head, 0)
    sizes = [_SIZE.unpack_from(head, _HEAD.size + i * _SIZE.size)[0] for i in range(n)]
    buffers = []
    for size in sizes:
        buf = bytearray(size)
        if size:
            got = conn.recv_bytes_into(buf)
            if got != size:
                raise EOFError(f"short buffer frame: {got} of {size} bytes")
        else:
            conn.recv_bytes()
        buffers.append(buf)
    body = memoryview(head)[_HEAD.size + n * _SIZE.size:]
    return pickle.loads(body, buffers=buffers)
