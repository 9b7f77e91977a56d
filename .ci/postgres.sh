#!/usr/bin/env bash
# postgres.sh - a throw-away PostgreSQL server on 127.0.0.1 for the store tests (Debian, run as root).
#
#   bash .ci/postgres.sh start   # install if needed, initdb into $PGCI_DIR, start, create the test database
#   bash .ci/postgres.sh stop    # stop the server this script started (by its recorded pid)
#   bash .ci/postgres.sh url     # the SQLAlchemy URL tests use (also written to $PGCI_DIR/url)
#
# Knobs: PGCI_PORT (default 55432), PGCI_DIR (default /var/lib/stereo-pgci).
set -euo pipefail
export PATH="$PATH:/usr/local/sbin:/usr/sbin:/sbin"   # runuser, slurmctld, mariadbd live there
PORT=${PGCI_PORT:-55432}
DIR=${PGCI_DIR:-/var/lib/stereo-pgci}
DATA=$DIR/data
URL="postgresql+psycopg://stereo:stereo@127.0.0.1:$PORT/stereo_test"

die() { echo "postgres.sh: ERROR: $*" >&2; exit 1; }
bindir() { ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1; }

start() {
  [ "$(id -u)" = 0 ] || die "run as root"
  if [ -z "$(bindir)" ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends postgresql >/dev/null
  fi
  local bin; bin=$(bindir); [ -n "$bin" ] || die "PostgreSQL binaries not found after install"
  install -d -o postgres -g postgres -m 0700 "$DIR"
  if [ ! -s "$DATA/PG_VERSION" ]; then
    runuser -u postgres -- "$bin/initdb" -D "$DATA" -A trust -U postgres >/dev/null
  fi
  if runuser -u postgres -- "$bin/pg_ctl" -D "$DATA" status >/dev/null 2>&1; then
    echo "postgres.sh: server already running in $DATA - reusing it"
  else
    runuser -u postgres -- "$bin/pg_ctl" -D "$DATA" -l "$DIR/server.log" -w -t 60 \
      -o "-p $PORT -k $DIR -c listen_addresses=127.0.0.1 -c fsync=off" start >/dev/null
    head -n 1 "$DATA/postmaster.pid" >"$DIR/started.pid"
    echo "postgres.sh: started PostgreSQL (pid $(cat "$DIR/started.pid")) on 127.0.0.1:$PORT"
  fi
  local psql=("$bin/psql" -h 127.0.0.1 -p "$PORT" -U postgres -v ON_ERROR_STOP=1 -q)
  "${psql[@]}" -tc "SELECT 1 FROM pg_roles WHERE rolname='stereo'" | grep -q 1 || \
    "${psql[@]}" -c "CREATE ROLE stereo LOGIN PASSWORD 'stereo' CREATEDB"
  "${psql[@]}" -tc "SELECT 1 FROM pg_database WHERE datname='stereo_test'" | grep -q 1 || \
    "${psql[@]}" -c "CREATE DATABASE stereo_test OWNER stereo"
  echo "$URL" >"$DIR/url"
  echo "$URL"
}

stop() {
  [ -s "$DIR/started.pid" ] || { echo "postgres.sh: nothing started by this script"; return 0; }
  local bin; bin=$(bindir)
  runuser -u postgres -- "$bin/pg_ctl" -D "$DATA" -m fast -w stop >/dev/null && echo "postgres.sh: stopped"
  rm -f "$DIR/started.pid"
}

case "${1:-start}" in
  start) start ;;
  stop) stop ;;
  url) echo "$URL" ;;
  *) echo "usage: $0 start|stop|url" >&2; exit 2 ;;
esac
