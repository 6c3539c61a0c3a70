#!/usr/bin/env python3
"""A Foxglove WebSocket client with nothing but the standard library, for soak measurements
(docs/benchmarks.md, "Soaks"): connects to `qube run ... --live HOST:PORT` (retrying until the
server is up), subscribes to every advertised channel, reads every message until the server
closes, and prints the counts as one JSON line.

    python3 scripts/fox_subscribe_all.py 127.0.0.1 8765 &
    target/release/qube run scenarios/mpc_balance.toml --realtime --live 127.0.0.1:8765
"""
import base64, json, os, socket, struct, sys, time
host, port = sys.argv[1], int(sys.argv[2])
for _ in range(200):
    try:
        s = socket.create_connection((host, port)); break
    except OSError:
        time.sleep(0.1)
key = base64.b64encode(os.urandom(16)).decode()
s.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
           "Sec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1\r\n\r\n").encode())
buf = b""
while b"\r\n\r\n" not in buf:
    buf += s.recv(4096)
hdr, buf = buf.split(b"\r\n\r\n", 1)
assert b" 101 " in hdr.split(b"\r\n")[0], hdr
def need(n):
    global buf
    while len(buf) < n:
        d = s.recv(1 << 16)
        if not d: raise EOFError
        buf += d
    out, buf = buf[:n], buf[n:]
    return out
def send_text(txt):
    p = txt.encode(); m = os.urandom(4)
    h = bytes([0x81]); n = len(p)
    h += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 else bytes([0x80 | 127]) + struct.pack(">Q", n)
    s.sendall(h + m + bytes(b ^ m[i % 4] for i, b in enumerate(p)))
sub_id = 0; counts = {"text": 0, "binary": 0, "bytes": 0}
try:
    while True:
        b0, b1 = need(2); op = b0 & 0x0F; n = b1 & 0x7F
        if n == 126: n = struct.unpack(">H", need(2))[0]
        elif n == 127: n = struct.unpack(">Q", need(8))[0]
        p = need(n)
        if op == 8: break
        if op == 9: continue
        if op == 1:
            counts["text"] += 1
            v = json.loads(p)
            if v.get("op") == "advertise":
                subs = []
                for c in v["channels"]:
                    subs.append({"id": sub_id, "channelId": c["id"]}); sub_id += 1
                send_text(json.dumps({"op": "subscribe", "subscriptions": subs}))
        elif op == 2:
            counts["binary"] += 1; counts["bytes"] += n
except EOFError:
    pass
print(json.dumps({"subscriptions": sub_id, **counts}))
