#!/usr/bin/env bash
# One call on a GPU machine that has no network: adapter info, every kernel against its CPU twin,
# the tuner at each preset's shapes, the benchmark, and tuned against defaults, as JSON.
#
#   tools/gpu-bench.sh prepare            # here, with the toolchain and the network
#   tools/gpu-bench.sh run OUT            # there, in the repository root (OUT: the output folder)
#
# `prepare` builds the release binary and downloads the Vulkan loader's .deb (the GPU machine's
# driver brings its ICD but not always the loader) into .gpu-bench/, which git ignores; that
# folder travels with the working tree (the device tool's `carry`). `run` unpacks the loader only
# where none is installed, then runs each step under its own time limit, the whole within
# GPU_BENCH_DEADLINE_S (default 450 s: under 8 minutes). Each step's output goes to OUT, at most
# six files: info.txt, check.txt, tune.jsonl, bench.jsonl, compare.json, log.txt. A step that
# fails or runs out of time is logged and the next one runs.
#
# GPU_BENCH_PRESETS (default: smolvla-expert pi05-expert smolvla-full pi05-full; a directory
# there means that checkpoint) and GPU_BENCH_COMPARE (default: smolvla-full; empty for none)
# choose what runs, GPU_BENCH_BIN the binary. CI rehearses the script on lavapipe with the shipped
# demo policy (.ci/run); the rehearsal before a real run uses the expert presets.
set -uo pipefail

here=$(cd "$(dirname "$0")/.." && pwd)
dir="$here/.gpu-bench"

prepare() {
    cd "$here" || exit 1
    grep -qx '/.gpu-bench/' .git/info/exclude 2>/dev/null || echo '/.gpu-bench/' >>.git/info/exclude
    cargo build --release --bin flashvla || exit 1
    mkdir -p "$dir/debs" /tmp/gpu-bench-apt/partial
    # Without debug info: the working tree that travels is limited to 64 MiB (~18 MB stripped).
    strip --strip-debug -o "$dir/flashvla" target/release/flashvla || exit 1
    # amd64 packages whatever this machine is (the GPU machines are x86-64).
    local o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/gpu-bench-apt'
    # shellcheck disable=SC2086
    apt-get $o update -qq && (cd "$dir/debs" && apt-get $o download -qq libvulkan1) || {
        echo "could not download libvulkan1; the run needs a loader on the GPU machine" >&2
    }
    du -sh "$dir"
    echo "prepared: carry .gpu-bench and run 'tools/gpu-bench.sh run \$OUT' on the GPU machine"
}

run() {
    local out=${1:?usage: tools/gpu-bench.sh run OUT}
    mkdir -p "$out" || exit 1
    local log="$out/log.txt"
    local bin=${GPU_BENCH_BIN:-$dir/flashvla}
    [ -x "$bin" ] || bin="$here/target/release/flashvla"
    [ -x "$bin" ] || { echo "no flashvla binary: run 'tools/gpu-bench.sh prepare' first" | tee "$log"; exit 1; }
    local start=$SECONDS deadline=${GPU_BENCH_DEADLINE_S:-450}
    say() { echo "[$((SECONDS - start)) s] $*" | tee -a "$log"; }
    # The loader, only where the machine has none (unpacking over a working one gains nothing).
    if ! ldconfig -p | grep -q 'libvulkan.so.1'; then
        for f in "$dir"/debs/*.deb; do [ -f "$f" ] && dpkg -x "$f" / && say "unpacked $(basename "$f")"; done
        ldconfig
    fi
    # NVIDIA's driver ships its ICD outside the loader's default search path on some images.
    if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json ] \
        && ! ls /usr/share/vulkan/icd.d/nvidia* /etc/vulkan/icd.d/nvidia* >/dev/null 2>&1; then
        export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
        say "VK_DRIVER_FILES=$VK_DRIVER_FILES"
    fi
    export FLASHVLA_TUNE=off RUST_LOG=${RUST_LOG:-warn}
    # step NAME LIMIT_S OUTFILE CMD...: appends CMD's stdout to OUTFILE within LIMIT_S (and the
    # overall deadline), its stderr to the log.
    step() {
        local name=$1 limit=$2 file=$3
        shift 3
        local left=$((deadline - (SECONDS - start)))
        [ "$left" -lt "$limit" ] && limit=$left
        if [ "$limit" -le 5 ]; then
            say "skip $name: the deadline is reached"
            return 1
        fi
        say "$name (limit ${limit} s)"
        local t0=$SECONDS
        timeout --kill-after=5 "$limit" "$@" >>"$file" 2>>"$log"
        local rc=$?
        say "$name: rc $rc in $((SECONDS - t0)) s"
        return $rc
    }
    step info 30 "$out/info.txt" "$bin" info
    step check 90 "$out/check.txt" "$bin" check
    local presets=${GPU_BENCH_PRESETS:-smolvla-expert pi05-expert smolvla-full pi05-full}
    # A preset's name, or a checkpoint directory.
    policy() { if [ -d "$1" ]; then echo --model "$1"; else echo --preset "$1"; fi; }
    for p in $presets; do
        # shellcheck disable=SC2046
        step "tune $p" 60 "$out/tune.jsonl" "$bin" tune $(policy "$p") --budget-s 30 --json --no-cache
    done
    for p in $presets; do
        # shellcheck disable=SC2046
        step "bench $p" 60 "$out/bench.jsonl" "$bin" bench $(policy "$p") --backend gpu --ticks 20 --reps 5 --json
    done
    for p in ${GPU_BENCH_COMPARE-smolvla-full}; do
        step "compare $p" 150 "$out/compare.json" "$bin" bench --preset "$p" --backend gpu \
            --compare-tuning --budget-s 40 --reps 5 --json
    done
    say "done in $((SECONDS - start)) s"
}

case "${1:-}" in
    prepare) prepare ;;
    run) shift; run "$@" ;;
    *) sed -n '2,20p' "$0"; exit 2 ;;
esac
