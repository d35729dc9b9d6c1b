#!/usr/bin/env bash
# A throw-away PostgreSQL server on loopback, for the registry's tests and benchmark.
#
#   scripts/postgres-test-server.sh start DIR   # prints the lines to eval: the server URL
#                                              # (XSLIDER_TEST_POSTGRES) and its PGPASSWORD
#   scripts/postgres-test-server.sh stop DIR    # stops it by the pid in its pid file
#
# Debian's server binaries (package postgresql); as root, the server runs as the `postgres`
# user, which the package creates. The cluster authenticates loopback TCP by password
# (scram-sha-256), so the tests exercise the credentials a real server asks for. Commits are
# not flushed one by one (synchronous_commit = off), the setting that matches the SQLite
# registry's (WAL with synchronous = NORMAL): a crash of the machine may lose the last
# commits, never consistency.
set -euo pipefail
action=${1:?usage: postgres-test-server.sh start|stop DIR}
dir=${2:?usage: postgres-test-server.sh start|stop DIR}
bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)
[ -n "$bin" ] || { echo "no PostgreSQL server binaries under /usr/lib/postgresql" >&2; exit 1; }
as=()
if [ "$(id -u)" = 0 ]; then as=(runuser -u postgres --); fi

case "$action" in
start)
    mkdir -p "$dir"
    dir=$(cd "$dir" && pwd)
    password=$(head -c 18 /dev/urandom | base64 | tr -d '/+=')
    umask 077
    printf '%s\n' "$password" >"$dir/password"
    if [ "$(id -u)" = 0 ]; then chown -R postgres "$dir"; fi
    "${as[@]}" "$bin/initdb" -D "$dir/data" -U xslider --pwfile="$dir/password" \
        --auth-host=scram-sha-256 --auth-local=peer -E UTF8 >"$dir/initdb.log" 2>&1 ||
        { cat "$dir/initdb.log" >&2; exit 1; }
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    "${as[@]}" "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 \
        -o "-p $port -k $dir -c listen_addresses=127.0.0.1 -c synchronous_commit=off -c max_connections=200" \
        start >/dev/null || { cat "$dir/server.log" >&2; exit 1; }
    echo "export XSLIDER_TEST_POSTGRES=postgres://xslider@127.0.0.1:$port/postgres"
    echo "export PGPASSWORD=$password"
    ;;
stop)
    pid_file="$dir/data/postmaster.pid"
    [ -f "$pid_file" ] || exit 0
    pid=$(head -n 1 "$pid_file")
    # SIGINT: PostgreSQL's fast shutdown (sessions are ended, no wait for clients).
    kill -INT "$pid" 2>/dev/null || exit 0
    for _ in $(seq 1 100); do kill -0 "$pid" 2>/dev/null || exit 0; sleep 0.1; done
    kill -KILL "$pid" 2>/dev/null || true
    ;;
*)
    echo "usage: postgres-test-server.sh start|stop DIR" >&2
    exit 2
    ;;
esac
