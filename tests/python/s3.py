"""An S3-compatible server on loopback for the fleet tests (moto's server mode), behind a small
proxy that can inject faults, and a boto3 client for the test's own uploads and checks.

usage:
  s3.py serve                      start moto and the proxy; print {"endpoint", "direct"} as one
                                   JSON line, then serve until stdin closes
  s3.py mkbucket BUCKET            (client commands talk to $S3_DIRECT, moto itself)
  s3.py put BUCKET KEY FILE
  s3.py public BUCKET KEY           make an object readable without credentials (plain HTTP)
  s3.py get BUCKET KEY FILE
  s3.py list BUCKET [PREFIX]       print the keys as a JSON list
  s3.py fault MODE [N]             set the proxy's fault (talks to $S3_PROXY):
                                   none; get_503_after N (object GETs after the first N answer
                                   503); get_cut_after N (they send half the body and close);
                                   upload_500 (multipart parts and completions answer 500)
Setting a fault prints what the proxy saw since the last one: {"failed", "requests", "bytes"}
(requests it failed, requests it passed on, body bytes it returned).
"""
import http.client
import http.server
import json
import os
import socket
import socketserver
import sys
import threading


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Fault:
    mode = "none"
    after = 0
    seen = 0
    failed = 0
    # Every request through the proxy and the body bytes it returned, since the last `fault`.
    requests = 0
    bytes_out = 0
    lock = threading.Lock()


def make_proxy(upstream_port):
    class Proxy(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *a):
            pass

        def body(self):
            n = int(self.headers.get("Content-Length") or 0)
            return self.rfile.read(n) if n else b""

        def reply(self, code, data=b"", headers=()):
            self.send_response(code)
            for k, v in headers:
                self.send_header(k, v)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def handle_any(self):
            data = self.body()
            if self.path.startswith("/__fault__"):
                cfg = json.loads(data or b"{}")
                with Fault.lock:
                    stats = {"failed": Fault.failed, "requests": Fault.requests, "bytes": Fault.bytes_out}
                    Fault.mode, Fault.after = cfg.get("mode", "none"), int(cfg.get("after", 0))
                    Fault.seen = Fault.failed = Fault.requests = Fault.bytes_out = 0
                return self.reply(200, json.dumps(stats).encode())
            is_object_get = self.command == "GET" and "?" not in self.path and self.path.count("/") >= 2
            is_upload = (self.command == "PUT" and "partNumber=" in self.path) or (
                self.command == "POST" and "uploadId=" in self.path)
            cut = False
            with Fault.lock:
                if is_object_get and Fault.mode.startswith("get_"):
                    Fault.seen += 1
                    if Fault.seen > Fault.after:
                        Fault.failed += 1
                        if Fault.mode == "get_503_after":
                            return self.reply(503, b"<Error><Code>SlowDown</Code></Error>")
                        cut = True
                if is_upload and Fault.mode == "upload_500":
                    Fault.failed += 1
                    return self.reply(500, b"<Error><Code>InternalError</Code></Error>")
            conn = http.client.HTTPConnection("127.0.0.1", upstream_port, timeout=60)
            headers = {k: v for k, v in self.headers.items() if k.lower() != "host"}
            headers["Host"] = self.headers.get("Host", "")
            conn.request(self.command, self.path, body=data, headers=headers)
            r = conn.getresponse()
            payload = r.read()
            with Fault.lock:
                Fault.requests += 1
                Fault.bytes_out += len(payload)
            self.send_response(r.status)
            for k, v in r.getheaders():
                # A HEAD answer keeps the object's length; others carry the body read here.
                keep_length = self.command == "HEAD" and k.lower() == "content-length"
                if keep_length or k.lower() not in ("content-length", "transfer-encoding", "connection"):
                    self.send_header(k, v)
            if self.command != "HEAD":
                self.send_header("Content-Length", str(len(payload)))
            self.end_headers()
            if cut:
                # Half the body, then the connection drops: a read that fails mid-transfer.
                self.wfile.write(payload[: len(payload) // 2])
                self.wfile.flush()
                self.close_connection = True
                try:
                    self.connection.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                return
            self.wfile.write(payload)
            conn.close()

        do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = handle_any

    return Proxy


class Server(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True


def serve():
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)

    direct = free_port()
    moto = ThreadedMotoServer(ip_address="127.0.0.1", port=direct, verbose=False)
    moto.start()
    proxy_port = free_port()
    srv = Server(("127.0.0.1", proxy_port), make_proxy(direct))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    print(json.dumps({"endpoint": f"http://127.0.0.1:{proxy_port}", "direct": f"http://127.0.0.1:{direct}"}), flush=True)
    sys.stdin.read()
    srv.shutdown()
    moto.stop()


def client():
    import boto3

    return boto3.client(
        "s3",
        endpoint_url=os.environ["S3_DIRECT"],
        aws_access_key_id="test",
        aws_secret_access_key="test",
        region_name="us-east-1",
    )


def main():
    cmd = sys.argv[1]
    if cmd == "serve":
        return serve()
    if cmd == "fault":
        body = json.dumps({"mode": sys.argv[2], "after": int(sys.argv[3]) if len(sys.argv) > 3 else 0})
        host = os.environ["S3_PROXY"].split("//")[1]
        conn = http.client.HTTPConnection(host)
        conn.request("POST", "/__fault__", body=body)
        print(conn.getresponse().read().decode())
        return
    c = client()
    if cmd == "mkbucket":
        c.create_bucket(Bucket=sys.argv[2])
    elif cmd == "put":
        c.upload_file(sys.argv[4], sys.argv[2], sys.argv[3])
    elif cmd == "public":
        c.put_object_acl(Bucket=sys.argv[2], Key=sys.argv[3], ACL="public-read")
    elif cmd == "get":
        c.download_file(sys.argv[2], sys.argv[3], sys.argv[4])
    elif cmd == "list":
        prefix = sys.argv[3] if len(sys.argv) > 3 else ""
        keys = []
        for page in c.get_paginator("list_objects_v2").paginate(Bucket=sys.argv[2], Prefix=prefix):
            keys += [o["Key"] for o in page.get("Contents", [])]
        print(json.dumps(sorted(keys)))
    else:
        sys.exit(f"unknown command {cmd}")


if __name__ == "__main__":
    main()
