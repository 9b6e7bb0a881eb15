#!/usr/bin/env bash
# The GPU check: every network on the GPU against the CPU engine, then the pipeline's speed table
# on the GPU beside the CPU, in one command, written to one file. See tools/README.md.
#
#   tools/gpu_check.sh bundle DIR     here: pack what a remote GPU machine needs into DIR
#                                     (hlcf.xz, the shipped frame, the Vulkan loader, this script)
#   bash gpu_check.sh [--out FILE]    there, inside DIR: the full-size networks, random weights
#   tools/gpu_check.sh --tiny [--bin HLCF] [--out FILE]
#                                     from a checkout: the tiny test networks (CI runs this on
#                                     lavapipe so that the check cannot rot)
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"

if [ "${1:-}" = bundle ]; then
  dir="${2:?usage: gpu_check.sh bundle DIR}"
  repo="$(cd "$here/.." && pwd)"
  bin="${HLCF_BIN:-${CARGO_TARGET_DIR:-$repo/target}/release/hlcf}"
  [ -x "$bin" ] || { echo "error: $bin is not built (cargo build --release)" >&2; exit 1; }
  mkdir -p "$dir"
  xz -T0 -6 -c "$bin" > "$dir/hlcf.xz"
  cp -r "$repo/data/sample" "$dir/sample"
  cp "$here/gpu_check.sh" "$dir/gpu_check.sh"
  # The Vulkan loader, for a machine whose driver is installed without it (many GPU containers).
  deb=$(ls /var/cache/apt/archives/libvulkan1_*.deb 2>/dev/null | head -1 || true)
  if [ -z "$deb" ]; then
    (cd "$dir" && apt-get download libvulkan1 >/dev/null 2>&1) || true
    deb=$(ls "$dir"/libvulkan1_*.deb 2>/dev/null | head -1 || true)
  fi
  if [ -n "$deb" ]; then
    rm -rf "$dir/vulkan" && dpkg-deb -x "$deb" "$dir/vulkan"
    rm -f "$dir"/libvulkan1_*.deb
  else
    echo "warning: no libvulkan1 package found: the bundle relies on the remote's Vulkan loader" >&2
  fi
  du -sh "$dir"
  echo "copy $dir to the GPU machine and run: cd $(basename "$dir") && bash gpu_check.sh"
  exit 0
fi

tiny=0
bin=""
out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --tiny) tiny=1 ;;
    --bin) bin="$2"; shift ;;
    --out) out="$2"; shift ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done

if [ "$tiny" = 1 ]; then
  repo="$(cd "$here/.." && pwd)"
  bin="${bin:-${CARGO_TARGET_DIR:-$repo/target}/release/hlcf}"
  data="$repo/data/sample"
  out="${out:-gpu_check_tiny.md}"
  pp="$repo/tests/fixtures/pointpillars" fr="$repo/tests/fixtures/faster_rcnn"
  nets=(--lidar-model-config "$pp/tiny_config.json" --lidar-keys "$pp/tiny_keys.tsv"
        --rgb-model-config "$fr/tiny_config.json" --rgb-keys "$fr/tiny_keys.tsv")
  check_nets=("${nets[@]}" --localizer-net tiny)
  # the tiny localizer is in the check above; the bench's Detection Recovery takes the baseline
  nets+=(--random-localizer none)
  frames=2
  # lavapipe compiles every kernel on the CPU: minutes on a cold cache
  limits=(900 300 300)
else
  # the bundle: hlcf.xz, sample/, vulkan/ beside this script
  cd "$here"
  if [ -z "$bin" ]; then
    [ -x hlcf ] || xz -d -k -c hlcf.xz > hlcf
    chmod +x hlcf
    bin="$here/hlcf"
  fi
  data="$here/sample"
  out="${out:-$here/gpu_check_results.md}"
  nets=()
  check_nets=()
  frames=20
  # within 8 minutes in all on one H100-class GPU
  limits=(240 150 90)
  # The Vulkan loader: the system's, else the bundled one.
  if ! ldconfig -p 2>/dev/null | grep -q 'libvulkan\.so\.1'; then
    lib=$(dirname "$(find "$here/vulkan" -name 'libvulkan.so.1' 2>/dev/null | head -1)")
    [ -n "$lib" ] && export LD_LIBRARY_PATH="$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  fi
  # The NVIDIA ICD where the driver registers none (its Vulkan lives in libGLX_nvidia).
  if [ -z "${VK_DRIVER_FILES:-}" ] && ! ls /usr/share/vulkan/icd.d/*nvidia* /etc/vulkan/icd.d/*nvidia* >/dev/null 2>&1; then
    if ldconfig -p 2>/dev/null | grep -q 'libGLX_nvidia\.so\.0'; then
      printf '{"file_format_version":"1.0.0","ICD":{"library_path":"libGLX_nvidia.so.0","api_version":"1.3"}}\n' > "$here/nvidia_icd.json"
      export VK_DRIVER_FILES="$here/nvidia_icd.json" VK_ICD_FILENAMES="$here/nvidia_icd.json"
    fi
  fi
fi

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
status=0
step() { # step NAME TIMEOUT_S CMD...: run, keep its stdout for the table, say how it ended
  local name="$1" limit="$2"; shift 2
  echo "== $name: $*" >&2
  local t0=$SECONDS rc=0
  timeout "$limit" "$@" > "$tmp/$name.out" 2> "$tmp/$name.err" || rc=$?
  echo "== $name: exit $rc after $((SECONDS - t0)) s" >&2
  { echo; echo "### $name (exit $rc, $((SECONDS - t0)) s)"; echo; echo '```'; echo "$*"; echo '```'; echo
    cat "$tmp/$name.out"
    if [ "$rc" != 0 ]; then echo; echo '```'; tail -20 "$tmp/$name.err"; echo '```'; fi; } >> "$tmp/table.md"
  [ "$rc" = 0 ] || status=1
}

{ echo "# hlcf GPU check"; echo; echo "$(date -u '+%Y-%m-%d %H:%M UTC'), $(uname -n), $(nproc) CPU cores"
  echo; echo "$("$bin" --version)$([ "$tiny" = 1 ] && echo ', tiny networks')"; } > "$tmp/table.md"
step gpu-check "${limits[0]}" "$bin" gpu-check --data "$data" --frame 000107 "${check_nets[@]}" --json "$tmp/gpu_check.json"
step bench-gpu "${limits[1]}" "$bin" bench --data "$data" --random-weights 1 --device gpu --frames "$frames" "${nets[@]}"
step bench-cpu "${limits[2]}" "$bin" bench --data "$data" --random-weights 1 --device cpu --frames 2 "${nets[@]}"
cp "$tmp/table.md" "$out"
echo "written: $out" >&2
exit $status
