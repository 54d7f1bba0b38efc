#!/usr/bin/env bash
# Run test files against another transformers release without touching .venv: that release and the
# huggingface-hub, tokenizers (and kernels) it pins go into a throw-away folder put ahead of the venv on PYTHONPATH.
#   bash benchmarks/transformers_floor.sh 5.18.0 tests/test_models.py tests/test_answer_hf.py
set -euo pipefail
cd "$(dirname "$0")/.."
version=$1; shift
dir=${TF_FLOOR_DIR:-/tmp/omnieqa-transformers}/$version
pip=(.venv/bin/python -m pip --disable-pip-version-check -q)
if [ ! -d "$dir/tf" ]; then
    "${pip[@]}" install --no-deps --target "$dir/tf" "transformers==$version"
    meta="$dir/tf/transformers-$version.dist-info/METADATA"
    # the hub and tokenizers it requires, and the kernels its extra names (the venv's newer kernels breaks it)
    mapfile -t pins < <({ grep -E "^Requires-Dist: (huggingface-hub|tokenizers)" "$meta" | grep -v "extra =="
                          grep -m1 "^Requires-Dist: kernels" "$meta"; } | sed 's/^Requires-Dist: //; s/ *;.*//')
    "${pip[@]}" install --target "$dir/deps" "${pins[@]}" 2>&1 | grep -v "dependency resolver\|requires" || true
fi
PYTHONPATH="$dir/tf:$dir/deps" .venv/bin/python -c "import transformers; print('transformers', transformers.__version__)"
PYTHONPATH="$dir/tf:$dir/deps" .venv/bin/python -m pytest -q -p no:cacheprovider "$@"
