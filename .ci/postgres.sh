# Sourced by .ci/run: a throw-away PostgreSQL server for the conditions-store tests.
# Installs Debian's postgresql when missing, starts a server on a Unix socket in a
# temporary folder (no TCP port), exports KFALIGN_TEST_PG_URL and stops the server
# and removes the folder when the calling shell exits. Run as root, the server runs
# as the user postgres (initdb refuses root).
kfalign_pg_bin() { ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true; }
if [ -z "$(kfalign_pg_bin)" ]; then
    echo "postgres.sh: installing Debian's postgresql"
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >/dev/null
fi
KFALIGN_PG_BIN="$(kfalign_pg_bin)"
KFALIGN_PG_DIR="$(mktemp -d /tmp/kfalign-pg.XXXXXX)"
if [ "$(id -u)" = 0 ]; then
    chown postgres "$KFALIGN_PG_DIR"
    kfalign_pg() { runuser -u postgres -- "$@"; }
    KFALIGN_PG_USER=postgres
else
    kfalign_pg() { "$@"; }
    KFALIGN_PG_USER="$(id -un)"
fi
kfalign_pg "$KFALIGN_PG_BIN/initdb" -D "$KFALIGN_PG_DIR/data" -A trust -U "$KFALIGN_PG_USER" >/dev/null
kfalign_pg "$KFALIGN_PG_BIN/pg_ctl" -D "$KFALIGN_PG_DIR/data" -l "$KFALIGN_PG_DIR/log" -w \
    -o "-k $KFALIGN_PG_DIR -c listen_addresses= -c fsync=off" start >/dev/null
kfalign_pg_stop() {
    kfalign_pg "$KFALIGN_PG_BIN/pg_ctl" -D "$KFALIGN_PG_DIR/data" -m fast -w stop >/dev/null 2>&1 || true
    rm -rf "$KFALIGN_PG_DIR"
}
trap kfalign_pg_stop EXIT
export KFALIGN_TEST_PG_URL="postgresql+psycopg://$KFALIGN_PG_USER@/postgres?host=$KFALIGN_PG_DIR"
echo "postgres.sh: PostgreSQL $("$KFALIGN_PG_BIN/postgres" --version | awk '{print $3}') on $KFALIGN_PG_DIR"
