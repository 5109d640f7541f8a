#!/usr/bin/env bash
# Runs integration tests on an emulated AVX-512 CPU, for machines without one: the tests
# that compare every ISA against the scalar oracle then exercise the AVX-512 paths too.
# Bochs 2.7 (Debian's build has EVEX) emulates a Skylake-X (AVX-512 F/CD/BW/DQ/VL) and
# boots Linux from a CD image whose initramfs holds the statically linked test binaries.
# Correctness only: the emulator's timings mean nothing.
#
# Usage (as root, for apt-get): scripts/avx512-emulated.sh [TEST...]   (default: kernels)
#   e.g. scripts/avx512-emulated.sh kernels ops_vs_candle
#   AVX512_EMU_ARGS="generated engine_structured" scripts/avx512-emulated.sh engine
#   (AVX512_EMU_ARGS: test-name filters, or any libtest arguments, for every binary)
# Needs deb.debian.org. About a minute to boot, then about 40 s for `kernels` and 3.5 min
# for `ops_vs_candle`. Bochs computes every float in software, so tests that run whole
# graphs (most of `engine`, `f16`) take hours: filter them.
#
# Found the hard way:
# - Linux 6.1 (bookworm) checks CPUID's XSAVE size against its own sum of the
#   components' offsets, which Bochs 2.7 reports inconsistently, and then turns AVX off;
#   bullseye's 5.10 only warns, so the guest runs 5.10.
# - With the guest's default compacted XSAVES the Winograd transform test failed in 2 of
#   10 runs (registers lost at a context switch, it seems: valgrind finds nothing
#   natively), with plain XSAVE (`noxsaves`, set below) in none of 15.
# - Bochs's F16C (`vcvtps2ph`) rounds exact ties away from zero, so f16's
#   `converters_are_bit_exact_with_the_software_conversion` fails here at the AVX2 path,
#   which converts with it, and passes on hardware.
# - Bochs ignores SIGTERM, and several left running share this folder's files: the script
#   stops its own with SIGKILL.
set -euo pipefail
cd "$(dirname "$0")/.."
root="$(pwd)"
tests=("${@:-kernels}")
work="${AVX512_EMU_DIR:-/tmp/sam-avx512-emu}"
mkdir -p "$work"

need="bochs bochsbios vgabios bochs-term xorriso isolinux syslinux-common cpio busybox-static"
# shellcheck disable=SC2086
dpkg -s $need >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq $need >/dev/null; }

kdeb="linux-image-5.10.0-32-cloud-amd64_5.10.223-1_amd64.deb"
if [ ! -f "$work/vmlinuz" ]; then
    curl -fsS -o "$work/$kdeb" "http://deb.debian.org/debian/pool/main/l/linux-signed-amd64/$kdeb"
    rm -rf "$work/k" && dpkg -x "$work/$kdeb" "$work/k"
    cp "$work"/k/boot/vmlinuz-* "$work/vmlinuz"
fi

# Static test binaries; --target keeps the proc macros (host crates) dynamic.
args=()
for t in "${tests[@]}"; do args+=(--test "$t"); done
CARGO_TARGET_DIR="$root/target/emulated" RUSTFLAGS="-C target-feature=+crt-static" \
    cargo test --release --target x86_64-unknown-linux-gnu -p sam-tests "${args[@]}" --no-run \
    --message-format=json 2>/dev/null \
    | sed -n 's/.*"executable":"\([^"]*\)".*/\1/p' > "$work/bins"
[ -s "$work/bins" ] || { echo "no test binary built for: ${tests[*]}" >&2; exit 1; }

rd="$work/rd"
rm -rf "$rd" "$work/iso" && mkdir -p "$rd"/{bin,dev,proc,tmp} "$work/iso/isolinux"
cp /bin/busybox "$rd/bin/busybox"
mknod -m 600 "$rd/dev/console" c 5 1
mknod -m 666 "$rd/dev/null" c 1 3
mknod -m 666 "$rd/dev/urandom" c 1 9  # proptest's seeds
mknod -m 666 "$rd/dev/random" c 1 8
# The tests find the bundled pairs and the shipped model at the paths they were built with.
mkdir -p "$rd$root/tests" "$rd$root/models"
cp -r "$root/data" "$rd$root/"
cp "$root"/models/sam-tiny.safetensors* "$rd$root/models/" 2>/dev/null || true
{
    echo '#!/bin/busybox sh'
    echo '/bin/busybox mount -t proc proc /proc'
    echo "cd $root/tests"
    echo 'b=/bin/busybox; $b grep -o -w -E "avx512f|avx512bw|avx512vl|avx2|fma|f16c" /proc/cpuinfo | $b sort -u | $b tr "\n" " "; echo'
    while read -r b; do
        n="$(basename "$b")"
        cp "$b" "$rd/bin/$n"
        echo "echo RUN $n ${AVX512_EMU_ARGS:-}; RUST_TEST_THREADS=1 /bin/$n ${AVX512_EMU_ARGS:-}; echo EXIT $n \$?"
    done < "$work/bins"
    echo 'echo ALLDONE; /bin/busybox sleep 3; /bin/busybox poweroff -f'  # the sleep lets the console drain
} > "$rd/init"
chmod +x "$rd/init"
(cd "$rd" && find . | cpio -o -H newc 2>/dev/null | gzip -1 > "$work/iso/isolinux/initrd.gz")
cp "$work/vmlinuz" "$work/iso/isolinux/vmlinuz"
cp /usr/lib/ISOLINUX/isolinux.bin /usr/lib/syslinux/modules/bios/ldlinux.c32 "$work/iso/isolinux/"
cat > "$work/iso/isolinux/isolinux.cfg" <<EOF
DEFAULT l
PROMPT 0
TIMEOUT 0
LABEL l
  KERNEL vmlinuz
  APPEND initrd=initrd.gz console=ttyS0,115200 loglevel=3 panic=-1 nosmp noapic nolapic_timer tsc=reliable mitigations=off noxsaves
EOF
xorriso -as mkisofs -quiet -o "$work/boot.iso" -b isolinux/isolinux.bin -c isolinux/boot.cat \
    -no-emul-boot -boot-load-size 4 -boot-info-table "$work/iso" 2>/dev/null

cat > "$work/bochsrc" <<EOF
megs: 2048
cpu: model=corei7_skylake_x, ips=400000000
romimage: file=/usr/share/bochs/BIOS-bochs-latest
vgaromimage: file=/usr/share/vgabios/vgabios.bin
ata0-master: type=cdrom, path=$work/boot.iso, status=inserted
boot: cdrom
display_library: term
com1: enabled=1, mode=file, dev=$work/serial.log
log: $work/bochs.log
panic: action=fatal
clock: sync=none
EOF
printf 'c\n' > "$work/debugger.rc"  # Debian's bochs starts in its debugger
log="$work/serial.log"
rm -f "$log"
# The term display needs a terminal: script(1) gives it one. The guest powers off when
# done; Bochs is stopped (it ignores SIGTERM) should it hang or run past the timeout.
TERM=xterm script -qfc "bochs-bin -q -f $work/bochsrc -rc $work/debugger.rc" /dev/null > "$work/bochs.out" 2>&1 &
emu=$!
start=$SECONDS
sleep 10
while ! grep -a -q "^ALLDONE" "$log" 2>/dev/null && [ $((SECONDS - start)) -lt "${AVX512_EMU_TIMEOUT:-7200}" ] && pgrep -P "$emu" -x bochs-bin >/dev/null; do
    sleep 5
done
sleep 5
pkill -9 -P "$emu" -x bochs-bin || true
tr -d '\r' < "$work/serial.log" > "$work/guest.log" 2>/dev/null || true
log="$work/guest.log"
grep -a -E "^(RUN|EXIT|test result|ALLDONE)|FAILED|panicked|avx512f" "$log" || true
grep -a -q "avx512f" "$log" || { echo "the guest saw no AVX-512 (see $log)" >&2; exit 1; }
grep -a -q "^ALLDONE" "$log" || { echo "the guest did not finish (see $log)" >&2; exit 1; }
if grep -a -E "^EXIT " "$log" | grep -v -q " 0$"; then echo "tests failed (see $log)" >&2; exit 1; fi
[ "$(grep -a -c "^test result: ok" "$log")" = "$(wc -l < "$work/bins")" ] || { echo "a test binary reported no result (see $log)" >&2; exit 1; }
echo "all tests passed on the emulated AVX-512 CPU"
