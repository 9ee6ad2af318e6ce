#!/bin/sh
# report.sh BUILD: the one-line JSON summary of `make check` from the runs' JSON lines.
b=$1
num() { sed -n "s/.*\"$2\": \([^,}]*\).*/\1/p" "$1" | head -n 1; }
worst() {  # the largest value of key $1 over the files after it
    key=$1
    shift
    for f in "$@"; do num "$f" "$key"; done | awk 'NR == 1 || $1 > m { m = $1 } END { print m }'
}
f32=$(worst max_rel_err "$b/host.json" "$b/check_f32_m4.json" "$b/check_f32_m0.json")
q15=$(worst max_abs_err "$b/host.json" "$b/check_q15_m4.json" "$b/check_q15_m0.json")
q15w=$(worst max_abs_err_omega_nn_rad_s "$b/host.json" "$b/check_q15_m4.json" \
    "$b/check_q15_m0.json")
n=$(num "$b/host.json" samples)
name=$(num policy.json name)
hidden=$(num policy.json hidden)
printf '{"policy": %s, "hidden": %s, "samples": %s, "max_rel_err_float32": %s, ' \
    "$name" "$hidden" "$n" "$f32"
printf '"max_abs_err_fixed": %s, "max_abs_err_fixed_omega_nn_rad_s": %s, ' "$q15" "$q15w"
printf '"bound_float32": %s, "bound_fixed": %s, ' \
    "$(num "$b/host.json" bound)" "$(sed -n '2p' "$b/host.json" | sed 's/.*"bound": \([^}]*\)}.*/\1/')"
printf '"instructions_per_update_m4": %s, "instructions_per_update_m0": %s, ' \
    "$(num "$b/count_f32_m4.json" instructions_per_update)" \
    "$(num "$b/count_q15_m0.json" instructions_per_update)"
printf '"instructions_per_update_m4_q15": %s, "instructions_per_update_m0_f32": %s, ' \
    "$(num "$b/count_q15_m4.json" instructions_per_update)" \
    "$(num "$b/count_f32_m0.json" instructions_per_update)"
printf '"cost_model_n2_17n": %s, "m4": "Cortex-M4F float32 on mps2-an386", ' \
    "$((hidden * hidden + 17 * hidden))"
printf '"m0": "Cortex-M0 q15 on microbit"}\n'
