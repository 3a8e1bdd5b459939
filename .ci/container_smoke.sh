#!/usr/bin/env bash
# Container smoke test: build the Dockerfile with podman, run the image as its non-root user with a
# read-only root filesystem on 127.0.0.1, probe /healthz and /readyz, enroll one fixture image and
# recognize another of the same person through the published port, then stop it.
#
# What this machine kind needs (measured): podman + runc (crun refuses its cgroup layout), cgroupfs, rlimits
# no higher than conmon's, and — since no container registry is reachable — a Debian bookworm base made
# with debootstrap from the apt mirror this machine is configured with, substituted for the Dockerfile's
# FROM by the BASE_IMAGE build argument. pip inside the build uses the host's pip settings, bind-mounted
# read-only for the build only (nothing of them ends up in the image; checked below).
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
PY=${PY:-.venv/bin/python}
TAG=localhost/activeface:smoke
BASE=localhost/activeface-base:bookworm-minbase
# A free loopback port unless one is given.
PORT=${ACTIVEFACE_SMOKE_PORT:-$("$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
# /data: a named volume (podman copies the image's app:app ownership into it; a tmpfs here comes up root's).
NAME=activeface-smoke-$$
started=$(date +%s)

missing=()
for tool in podman runc debootstrap; do command -v "$tool" >/dev/null || missing+=("$tool"); done
if ((${#missing[@]})); then
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y -q podman runc debootstrap >/dev/null 2>&1 \
    || { apt-get update -q >/dev/null && apt-get install -y -q podman runc debootstrap >/dev/null; }
fi

WORK=$(mktemp -d /tmp/activeface-container.XXXXXX)
cleanup() {
  podman rm -f "$NAME" >/dev/null 2>&1 || true
  podman volume rm -f "$NAME-data" >/dev/null 2>&1 || true
  # The built image (~730 MB) is not kept; the debootstrapped base is, for the next run.
  podman rmi -f "$TAG" >/dev/null 2>&1 || true
  rm -rf "$WORK"
}
trap cleanup EXIT

cat >"$WORK/containers.conf" <<'EOF'
[containers]
default_ulimits = ["nofile=20000:20000", "nproc=32768:32768"]

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
EOF
export CONTAINERS_CONF=$WORK/containers.conf

# The first Debian mirror the apt sources name (deb822 .sources or one-line .list).
mirror() {
  local uri
  uri=$(grep -hE '^URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null | awk '{print $2}' | grep -v security | head -n1 || true)
  if [[ -z $uri ]]; then
    uri=$(grep -hE '^deb ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null \
      | grep -v security | awk '{print $2}' | grep debian | head -n1 || true)
  fi
  echo "${uri:-http://deb.debian.org/debian}"
}

if ! podman image exists "$BASE"; then
  echo "container smoke: debootstrap bookworm from $(mirror)"
  debootstrap --variant=minbase --include=python3-venv bookworm "$WORK/rootfs" "$(mirror)" >"$WORK/debootstrap.log" 2>&1 \
    || { tail -n 30 "$WORK/debootstrap.log"; exit 1; }
  rm -rf "$WORK"/rootfs/var/cache/apt/archives/*.deb "$WORK"/rootfs/var/lib/apt/lists/*
  tar -C "$WORK/rootfs" -c . | podman import --change 'CMD ["/bin/bash"]' - "$BASE" >/dev/null
  rm -rf "$WORK/rootfs"
fi

# The host's effective pip settings (config files and PIP_* variables) as one file mounted at /etc/pip.conf,
# plus every local path those settings name, each read-only at the same place.
mounts=()
while IFS= read -r line; do mounts+=("$line"); done < <("$PY" - "$WORK/pip.conf" <<'EOF'
import configparser, os, re, subprocess, sys
out = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True).stdout
merged = configparser.ConfigParser()
merged["global"] = {}
paths = set()
for line in out.splitlines():
    m = re.match(r"^[^.]*\.([\w-]+)='(.*)'$", line)
    if not m:
        continue
    key, value = m.groups()
    merged["global"][key] = value
    for word in value.split():
        path = word.removeprefix("file://")
        if path.startswith("/") and os.path.exists(path):
            path = os.path.realpath(path)
            # A local "simple" index links its files relative to itself (../../files/…): mount its parent.
            paths.add(os.path.dirname(path) if os.path.basename(path) == "simple" else path)
with open(sys.argv[1], "w") as fh:
    merged.write(fh)
print(f"{sys.argv[1]}:/etc/pip.conf:ro")
for path in sorted(paths):
    print(f"{path}:{path}:ro")
EOF
)
build_args=(--build-arg "BASE_IMAGE=$BASE" --network host --layers=false -t "$TAG")
for m in "${mounts[@]}"; do build_args+=(-v "$m"); done
echo "container smoke: podman build (base $BASE)"
podman build "${build_args[@]}" -f Dockerfile . >"$WORK/build.log" 2>&1 || { tail -n 40 "$WORK/build.log"; exit 1; }

# Nothing of the build-time pip settings may be left in the image.
# (podman leaves an empty mount point behind; content is what must not be there. A path the base image
# has itself, e.g. Debian's own CA bundle, is the base's.)
for m in "${mounts[@]}"; do
  target=${m#*:}; target=${target%:ro}
  if podman run --rm --network none "$BASE" test -s "$target"; then continue; fi
  podman run --rm --network none --entrypoint /bin/sh "$TAG" -c \
    "if test -d '$target'; then test -z \"\$(ls -A '$target')\"; else test ! -s '$target'; fi" \
    || { echo "container smoke: build-time pip setting $target is in the image"; exit 1; }
done

KEY=$("$PY" -c 'from service.auth import generate_key; print(generate_key())')
LINE=$("$PY" -c "from service.auth import hash_key_line; print(hash_key_line(key_id='smoke', role='operator', key='$KEY'))")
podman run -d --name "$NAME" --read-only -v "$NAME-data:/data" --tmpfs /tmp \
  --user 10001:10001 -p "127.0.0.1:$PORT:8080" -e "ACTIVEFACE_API_KEYS=[\"$LINE\"]" "$TAG" >/dev/null

uid=$(podman exec "$NAME" id -u)
[[ $uid == 10001 ]] || { echo "container smoke: runs as uid $uid, not 10001"; exit 1; }
if podman exec "$NAME" touch /opt/activeface/x 2>/dev/null; then
  echo "container smoke: the root filesystem is writable"; exit 1
fi

"$PY" - "$PORT" "$KEY" "$REPO/tests/fixtures/pointing04" <<'EOF' || { podman logs "$NAME" | tail -n 40; exit 1; }
import sys, time, httpx
port, key, fixtures = sys.argv[1], sys.argv[2], sys.argv[3]
base = f"http://127.0.0.1:{port}"
deadline = time.monotonic() + 120
while True:
    try:
        if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
            break
    except httpx.HTTPError:
        pass
    if time.monotonic() > deadline:
        sys.exit("container smoke: /readyz never answered 200")
    time.sleep(1)
assert httpx.get(f"{base}/healthz").json()["status"] == "ok"
h = {"Authorization": f"Bearer {key}"}
assert httpx.get(f"{base}/v1/persons", timeout=10).status_code == 401  # keys are enforced
person = httpx.post(f"{base}/v1/persons", json={"name": "person01"}, headers=h, timeout=10).json()
with open(f"{fixtures}/Person01/person01146+0+0.jpg", "rb") as fh:
    r = httpx.post(f"{base}/v1/persons/{person['id']}/faces", files={"image": fh}, headers=h, timeout=60)
assert r.status_code == 201, r.text
with open(f"{fixtures}/Person01/person01244+0-30.jpg", "rb") as fh:
    r = httpx.post(f"{base}/v1/recognize", files={"image": fh}, headers=h, timeout=60)
face = r.json()["faces"][0]
assert face["identity"]["name"] == "person01", r.text
print(f"container smoke: enrolled and recognized person01 (frc {face['frc']:.2f}) on 127.0.0.1:{port}")
EOF
podman stop -t 10 "$NAME" >/dev/null
echo "container smoke: passed in $(($(date +%s) - started)) s (uid 10001, read-only root filesystem)"
