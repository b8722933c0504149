# Sourced by scripts/test and scripts/bench-queue: starts a throwaway
# PostgreSQL (Debian's postgresql, installed when missing; initdb into a
# temporary folder, a free loopback port), stopped and removed at exit, and
# exports its URL (without a database) as SWEEP_TEST_POSTGRES.
#   start_throwaway_postgres [-c name=value ...]   extra server settings
start_throwaway_postgres() {
  local sudo="" pgbin port
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  pgbin="$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)"
  if [ -z "$pgbin" ]; then
    $sudo apt-get update -q
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql
    pgbin="$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)"
  fi
  PG_DIR="$(mktemp -d /tmp/sweep-pg.XXXXXX)"
  PG_AS=()
  if [ "$(id -u)" -eq 0 ]; then
    # PostgreSQL refuses to run as root: the package's postgres user runs it.
    chown postgres: "$PG_DIR"
    PG_AS=(runuser -u postgres --)
  fi
  PG_BIN="$pgbin"
  port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
  "${PG_AS[@]}" "$pgbin/initdb" -A trust -U sweep -E UTF8 --no-sync -D "$PG_DIR/data" >"$PG_DIR/initdb.log"
  "${PG_AS[@]}" "$pgbin/pg_ctl" -D "$PG_DIR/data" -l "$PG_DIR/server.log" -w -o \
    "-p $port -k $PG_DIR -c listen_addresses=127.0.0.1 -c max_connections=300 $*" start >/dev/null
  trap '"${PG_AS[@]}" "$PG_BIN/pg_ctl" -D "$PG_DIR/data" -m fast stop >/dev/null 2>&1; rm -rf "$PG_DIR"' EXIT
  export SWEEP_TEST_POSTGRES="postgres://sweep@127.0.0.1:$port"
  echo "PostgreSQL $("$pgbin/postgres" --version | awk '{print $3}') on 127.0.0.1:$port ($PG_DIR)"
}
