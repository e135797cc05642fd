#!/bin/sh
# Remakes tests/data/identified-<plant>.toml and identified-<plant>-gains.toml: for each fixed
# plant of the family, `gimbal-rt commission` busless with the 20 s excitation the identify
# tests use (tests/test_identify_fit.py), its design spec the default
# (gimbal_rt/identify/commission-spec.toml); DIR/params.toml and DIR/gains.toml copied here
# with a first line saying so. Run from the repository's root: sh tests/data/identified-make.sh
# (a few minutes: each design takes tens of seconds). tests/test_identify_fit.py checks that a
# fresh identification still agrees with these files; tests/test_identify_table42.py uses them.
set -eu
for plant in heavy light sticky; do
    dir=$(mktemp -d)
    .venv/bin/python -m gimbal_rt.cli commission --out-dir "$dir" --bus none --duration 20 \
        --plant "tests/data/plant-$plant.toml" >"$dir/commission.txt"
    how="made by tests/data/identified-make.sh: gimbal-rt commission --out-dir DIR --bus none --duration 20 --plant tests/data/plant-$plant.toml"
    { echo "# tests/data/identified-$plant.toml: DIR/params.toml, $how"; cat "$dir/params.toml"; } \
        >"tests/data/identified-$plant.toml"
    { echo "# tests/data/identified-$plant-gains.toml: DIR/gains.toml, $how"; cat "$dir/gains.toml"; } \
        >"tests/data/identified-$plant-gains.toml"
    rm -r "$dir"
done
