-- wrk script for POST /v1/policies/{channel}/act: the body comes from the
-- file named by WRK_BODY (written by `sweep bench act --request-body json`);
-- prints one JSON line with throughput and latency percentiles at the end.
-- Without WRK_BODY it sends plain GETs (the ceiling rows on /healthz).
local path = os.getenv("WRK_BODY")
if path then
  local f = assert(io.open(path, "rb"))
  wrk.method = "POST"
  wrk.body = f:read("*a")
  f:close()
  wrk.headers["content-type"] = "application/json"
end

function done(summary, latency, requests)
  local errors = summary.errors.connect + summary.errors.read + summary.errors.write
    + summary.errors.status + summary.errors.timeout
  io.write(string.format(
    '{"tool": "wrk", "requests": %d, "errors": %d, "seconds": %.3f, "requests_per_second": %.1f, '
      .. '"p50_us": %d, "p99_us": %d, "p999_us": %d}\n',
    summary.requests, errors, summary.duration / 1e6, summary.requests / (summary.duration / 1e6),
    latency:percentile(50), latency:percentile(99), latency:percentile(99.9)))
end
