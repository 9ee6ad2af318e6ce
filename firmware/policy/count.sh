#!/bin/sh
# count.sh BOARD ELF: instructions per policy update on a QEMU board. QEMU translates one
# instruction per block (-singlestep) and logs every block it executes (-d exec,nochain), so
# the log has one line per executed instruction; the lines between the harness's calls to
# bench_mark around each update, less those around an empty pair (the calls themselves),
# are that update's instructions (the call into the policy included). Prints one JSON line.
set -e
board=$1
elf=$2
mark=$(arm-none-eabi-nm "$elf" | awk '$3 == "bench_mark" { print $1 }')
[ -n "$mark" ] || { echo "no bench_mark in $elf" >&2; exit 1; }
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
mkfifo "$dir/trace"
timeout 600 qemu-system-arm -M "$board" -display none -serial none -monitor none \
    -chardev file,id=semi,path="$dir/out" -semihosting-config enable=on,target=native,chardev=semi \
    -kernel "$elf" -singlestep -d exec,nochain -D "$dir/trace" &
qemu=$!
awk -v mark="$mark" -v board="$board" '
    /^Trace/ {
        split($4, f, "/")
        if (f[2] == mark) { hits++; next }
        if (hits > 0) gap[hits]++
    }
    END {
        n = int(hits / 4)
        if (n == 0) { print "no updates counted" > "/dev/stderr"; exit 1 }
        for (i = 0; i < n; i++) {
            c = gap[4 * i + 1] - gap[4 * i + 3]
            sum += c
            if (i == 0 || c < lo) lo = c
            if (i == 0 || c > hi) hi = c
        }
        printf "{\"board\": \"%s\", \"updates\": %d, \"instructions_per_update\": %.0f, " \
               "\"min\": %d, \"max\": %d}\n", board, n, sum / n, lo, hi
    }' "$dir/trace"
wait $qemu
grep -q counted "$dir/out"
