#!/usr/bin/env bash
# Make a Python base image without any image registry: a Debian root file system from
# debootstrap (the release and the package mirror of this host's apt sources), Python 3 in a
# virtual environment on PATH (so `pip install` works as in python:3.11-slim), imported with
# `docker import`. It trusts this host's certificate authorities (its CA bundle, which pip uses
# too), so that builds on it reach package indexes the way this host does. For hosts where
# `docker pull` cannot reach a registry:
#
#   deploy/base-image.sh [IMAGE]          # default IMAGE: covrl-base:<release>
#   docker build --network host --build-arg BASE_IMAGE=IMAGE -t covrl .
#
# An existing IMAGE is kept (say so and exit 0); REBUILD_BASE=1 makes it again.
# Needs root, debootstrap and a running Docker engine.
set -euo pipefail

die() { echo "base-image.sh: $*" >&2; exit 2; }

[ "$(id -u)" -eq 0 ] || die "debootstrap needs root; run as root (or with sudo)"
command -v debootstrap >/dev/null || die "debootstrap is missing: apt-get install debootstrap"
docker info >/dev/null 2>&1 || die "no Docker engine answers; start one (dockerd &) and retry"
[ -r /etc/os-release ] || die "/etc/os-release is missing: cannot tell which Debian release to use"

suite=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
[ -n "$suite" ] || die "/etc/os-release names no VERSION_CODENAME; set one Debian release name"
image=${1:-covrl-base:$suite}

if [ "${REBUILD_BASE:-0}" != 1 ] && docker image inspect "$image" >/dev/null 2>&1; then
    echo "base image $image exists: reused (REBUILD_BASE=1 makes it again)"
    exit 0
fi

# The mirror: the first apt source (one-line or deb822 format) that carries $suite itself.
mirror=$(
    {
        cat /etc/apt/sources.list 2>/dev/null || true
        cat /etc/apt/sources.list.d/*.list 2>/dev/null || true
    } | awk -v s="$suite" '$1 == "deb" { for (i = 3; i <= NF; i++) if ($i == s) { print $2; exit } }'
)
if [ -z "$mirror" ]; then
    mirror=$(cat /etc/apt/sources.list.d/*.sources 2>/dev/null | awk -v s="$suite" '
        /^[[:space:]]*$/ { if (u != "" && ok) { print u; exit } u = ""; ok = 0; next }
        $1 == "URIs:" { u = $2 }
        $1 == "Suites:" { for (i = 2; i <= NF; i++) if ($i == s) ok = 1 }
        END { if (u != "" && ok) print u }' | head -n 1)
fi
[ -n "$mirror" ] || die "no apt source for '$suite' in /etc/apt/sources.list{,.d}; add one"

root=$(mktemp -d /var/tmp/covrl-rootfs.XXXXXX)
trap 'rm -rf "$root"' EXIT
echo "debootstrap $suite from $mirror into $root"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    "$suite" "$root" "$mirror" >"$root.log" 2>&1 || {
    tail -n 20 "$root.log" >&2
    die "debootstrap failed (log above, full log in $root.log)"
}
rm -f "$root.log"

# The same apt source inside, so that images built on this base can apt-get install.
printf 'deb %s %s main\n' "$mirror" "$suite" >"$root/etc/apt/sources.list"
bundle=/etc/ssl/certs/ca-certificates.crt
[ ! -s "$bundle" ] || cp "$bundle" "$root$bundle"
chroot "$root" python3 -m venv /opt/python
chroot "$root" /opt/python/bin/python -m pip --version
# Caches, documentation and locales an image does not need.
rm -rf "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* \
    "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/var/log/*
find "$root"/usr/share/locale -mindepth 1 -maxdepth 1 ! -name 'locale.alias' -exec rm -rf {} +

tar -C "$root" --numeric-owner -c . | docker import \
    --change 'ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change "ENV PIP_CERT=$bundle" \
    --change 'CMD ["python3"]' \
    --message "debootstrap $suite (minbase, python3 venv in /opt/python)" \
    - "$image" >/dev/null
echo "base image $image: $(docker image inspect --format '{{.Size}}' "$image" | awk '{ printf "%.0f MB", $1 / 1e6 }')"
