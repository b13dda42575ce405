#!/bin/sh
# Rewrites the replay reports under docs/report/ (docs/service.md "Replay report"):
#   px4_quadrotor_local/  the real PX4 log ../shared/flightdata/px4_quadrotor_local.ulg
#   sim_cutoff/           a simulator flight from a full pack to the battery cutoff
# Run from the repository root: sh docs/report/make_reports.sh   (about a minute)
set -eu
BIN=$(cd "${BIN:-.venv/bin}" && pwd)   # absolute: the sim replay runs from another folder
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

# The PX4 log: the profile docs/BENCHMARKS.md section 2 assumes for it (8S from the log's BAT1_N_CELLS, a
# mass and 15" props that give its ~580 W hover by momentum theory); PX4 had no capacity set, so neither do we.
"$BIN/powersvc" profile new --name px4-8s-assumed --mass-kg 5.5 --rotors 4 --rotor-radius-m 0.19 --arm-m 0.35 \
    --cells 8 --capacity-ah 10.0 > "$WORK/px4-8s-assumed.toml"
rm -rf docs/report/px4_quadrotor_local
"$BIN/powersvc" replay ../shared/flightdata/px4_quadrotor_local.ulg --profile "$WORK/px4-8s-assumed.toml" \
    --capacity-unknown --no-progress --jobs 1 --report docs/report/px4_quadrotor_local > /dev/null

# The simulator: sim/scenarios/fly_to_cutoff.toml (laps until the battery's cutoff voltage, then the
# emergency landing) from a full pack, its tlog replayed with the profile the simulator flew.
"$BIN/powersim" --scenario sim/scenarios/fly_to_cutoff.toml --initial-soc 1.0 --tlog "$WORK/fly_to_cutoff.tlog" > /dev/null
rm -rf docs/report/sim_cutoff
ROOT=$(pwd)
# replayed from the temporary folder, so that the report's summary names the log without a machine path
(cd "$WORK" && "$BIN/powersvc" replay fly_to_cutoff.tlog --profile generic-1500 --no-progress --jobs 1 \
    --report "$ROOT/docs/report/sim_cutoff" > /dev/null)
echo "wrote docs/report/px4_quadrotor_local/index.md and docs/report/sim_cutoff/index.md"
