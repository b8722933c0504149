"""REST client for the sweep service (standard library urllib only)."""

import json
import time
import urllib.error
import urllib.parse
import urllib.request

from .policy import Policy
from .signing import verify_document

FINAL_STATES = ("succeeded", "failed", "cancelled")


class ApiError(RuntimeError):
    """A non-2xx answer: `status`, and the server's error `code`, `field`."""

    def __init__(self, status, body):
        self.status = status
        self.body = body
        err = body.get("error", {}) if isinstance(body, dict) else {}
        self.code = err.get("code", "")
        self.field = err.get("field", "")
        super().__init__(f"HTTP {status}: {err.get('message', body)}")


class Client:
    def __init__(self, base_url, token=None, timeout=30.0):
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.timeout = timeout

    def request(self, method, path, body=None, headers=None):
        data = None if body is None else json.dumps(body).encode("utf-8")
        req = urllib.request.Request(self.base_url + path, data=data, method=method)
        req.add_header("Accept", "application/json")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        for k, v in (headers or {}).items():
            req.add_header(k, v)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                text = resp.read().decode("utf-8")
        except urllib.error.HTTPError as e:
            text = e.read().decode("utf-8", "replace")
            try:
                parsed = json.loads(text)
            except ValueError:
                parsed = text
            raise ApiError(e.code, parsed) from None
        return json.loads(text) if text else None

    def submit(self, spec, idempotency_key=None):
        """POST /v1/experiments: the experiment row (id, state, ...)."""
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else None
        return self.request("POST", "/v1/experiments", spec, headers)

    def experiment(self, id):
        return self.request("GET", f"/v1/experiments/{urllib.parse.quote(id, safe='')}")

    def wait(self, id, timeout=600.0, interval=1.0):
        """Polls until the experiment is succeeded, failed or cancelled; returns
        its row. Raises TimeoutError when `timeout` seconds pass first."""
        deadline = time.monotonic() + timeout
        while True:
            row = self.experiment(id)
            if row.get("state") in FINAL_STATES:
                return row
            if time.monotonic() >= deadline:
                raise TimeoutError(f"experiment {id} still {row.get('state')} after {timeout} s")
            time.sleep(interval)

    def policy_document(self, channel):
        """GET /v1/policies/{channel} as JSON (channel, channel@VERSION or latest)."""
        return self.request("GET", f"/v1/policies/{urllib.parse.quote(channel, safe='@')}")

    def policy(self, channel):
        """The policy on `channel`, its sha256 checked (IntegrityError if not)."""
        return Policy(self.policy_document(channel), verify_sha256=True)

    def act(self, channel, rows, positions, agent=0, last_move=None, greedy=False, seed=0, version=0):
        """The server's Act (POST /v1/policies/{channel}/act)."""
        body = {"rows": list(rows), "positions": [[int(x), int(y)] for x, y in positions], "agent": agent,
                "greedy": greedy, "seed": seed, "version": version, "last_move": last_move}
        return self.request("POST", f"/v1/policies/{urllib.parse.quote(channel, safe='@')}/act", body)

    def keys(self):
        return self.request("GET", "/v1/keys")

    @staticmethod
    def verify_signature(policy, trusted_public_key_hex):
        """Ed25519 check of the policy's signature (needs `cryptography`);
        raises SignatureError, returns the key id that verified."""
        doc = policy.doc if isinstance(policy, Policy) else policy
        return verify_document(doc, trusted_public_key_hex)
