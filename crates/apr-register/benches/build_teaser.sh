#!/bin/bash
# The peer of benches/peer_teaser.py, as it was built on this machine class (docs/PERFORMANCE.md):
# TEASER++ is not on PyPI, and its CMake build downloads pmc, tinyply and spectra from GitHub,
# which these machines cannot reach. Paths are the ones used here; adapt VENV and MIRROR.
#
# Build TEASER++ Python bindings (teaserpp_python) from source into
# /work/peers-work/venv, offline except for PyPI (build tools only).
# Sources come from local bare-git snapshots under /work/.mirror
# (brought in with the session's `fetch` tool):
#   MIT-SPARK/TEASER-plusplus  (HEAD = f91cfdb)
#   jingnanshi/pmc             (HEAD)
#   ddiakopoulos/tinyply       (HEAD)
#   jingnanshi/spectra         (commit 5c4fb1d, as pinned by TEASER)
#   eigen-mirror/eigen         (tag 3.4.0, headers installed locally)
# Re-runnable: wipes and recreates $ROOT each time.
# Uses at most 2 build jobs and nice -n 10.
set -euo pipefail

VENV=/work/peers-work/venv
ROOT=/work/peers-work/teaser-build
MIRROR=/work/.mirror
JOBS=2
export CMAKE_BUILD_PARALLEL_LEVEL=$JOBS
NICE="nice -n 10"
PY=$VENV/bin/python

t0=$(date +%s)

# 0. build tools into the venv (PyPI is reachable; pinned to the versions used)
$VENV/bin/pip install -q "cmake==4.5.1" "scikit-build-core==1.2.1" "pybind11==3.1.0"
CMAKE=$VENV/bin/cmake
export PATH=$VENV/bin:$PATH   # venv's ninja + cmake

# 1. unpack sources from the snapshots
rm -rf "$ROOT"
mkdir -p "$ROOT/src"
unpack() {  # <mirror git dir> <rev> <dest>
  # Snapshots lack blobs >= 4 MiB (e.g. TEASER's example .ply data), so
  # plain `git archive` fails. Load the tree into a throw-away index, drop
  # the entries whose blobs are absent, and check out the rest.
  local g=$1 rev=$2 dest=$3 idx missing
  mkdir -p "$dest"; idx=$(mktemp)
  GIT_INDEX_FILE=$idx git --git-dir="$g" read-tree "$rev"
  missing=$(git --git-dir="$g" ls-tree -r "$rev" | awk '$2=="blob"{print $3" "$4}' |
    while read -r sha path; do git --git-dir="$g" cat-file -e "$sha" 2>/dev/null || echo "$path"; done)
  if [ -n "$missing" ]; then
    echo "skipping files missing from snapshot $g:"; echo "$missing" | sed 's/^/   /'
    echo "$missing" | GIT_INDEX_FILE=$idx git --git-dir="$g" update-index --force-remove --stdin
  fi
  GIT_INDEX_FILE=$idx git --git-dir="$g" --work-tree="$dest" checkout-index -a -f
  rm -f "$idx"
}
unpack $MIRROR/MIT-SPARK+TEASER-plusplus/repo HEAD "$ROOT/src/teaser"
unpack $MIRROR/jingnanshi+pmc/repo            HEAD "$ROOT/src/pmc"
unpack $MIRROR/ddiakopoulos+tinyply/repo      HEAD "$ROOT/src/tinyply"
unpack $MIRROR/jingnanshi+spectra/repo        5c4fb1de050847988faaaaa50f60e7d3d5f16143 "$ROOT/src/spectra"
unpack $MIRROR/eigen-mirror+eigen/repo        3.4.0 "$ROOT/src/eigen"
git --git-dir=$MIRROR/MIT-SPARK+TEASER-plusplus/repo rev-parse HEAD > "$ROOT/TEASER_COMMIT"

# 2. Eigen 3.4.0: header-only install (gives Eigen3Config.cmake for find_package)
$NICE $CMAKE -S "$ROOT/src/eigen" -B "$ROOT/eigen-build" -G Ninja \
  -DCMAKE_INSTALL_PREFIX="$ROOT/eigen-install" \
  -DBUILD_TESTING=OFF -DEIGEN_BUILD_DOC=OFF -DEIGEN_BUILD_PKGCONFIG=OFF \
  > "$ROOT/eigen-configure.log" 2>&1
$NICE $CMAKE --install "$ROOT/eigen-build" > "$ROOT/eigen-install.log" 2>&1

# 3. build + install the wheel with scikit-build-core, no build isolation,
#    FetchContent redirected to the local sources (fully disconnected).
cd "$ROOT/src/teaser"
$NICE $VENV/bin/pip wheel . --no-build-isolation --no-deps -v -w "$ROOT/dist" \
  -C build-dir="$ROOT/skbuild" \
  -C cmake.build-type=Release \
  -C build.tool-args=-j$JOBS \
  -C cmake.define.BUILD_PYTHON_BINDINGS=ON \
  -C cmake.define.BUILD_TESTS=OFF \
  -C cmake.define.BUILD_TEASER_FPFH=OFF \
  -C cmake.define.BUILD_DOC=OFF \
  -C cmake.define.BUILD_SHARED_LIBS=OFF \
  -C cmake.define.Eigen3_DIR="$ROOT/eigen-install/share/eigen3/cmake" \
  -C cmake.define.FETCHCONTENT_FULLY_DISCONNECTED=ON \
  -C cmake.define.FETCHCONTENT_SOURCE_DIR_PMC="$ROOT/src/pmc" \
  -C cmake.define.FETCHCONTENT_SOURCE_DIR_TINYPLY="$ROOT/src/tinyply" \
  -C cmake.define.FETCHCONTENT_SOURCE_DIR_SPECTRA="$ROOT/src/spectra" \
  > "$ROOT/wheel-build.log" 2>&1 || { tail -60 "$ROOT/wheel-build.log"; exit 1; }

$VENV/bin/pip install --force-reinstall --no-deps "$ROOT"/dist/teaserpp_python-*.whl
mkdir -p /work/peers-work/dl
cp "$ROOT"/dist/teaserpp_python-*.whl /work/peers-work/dl/

t1=$(date +%s)
echo "TEASER++ commit: $(cat "$ROOT/TEASER_COMMIT")"
echo "build time: $((t1 - t0)) s"

# 4. smoke test
cd /tmp
$PY - <<'EOF'
import numpy as np, teaserpp_python
rng = np.random.default_rng(0)
N = 100
src = rng.uniform(-1, 1, (3, N))
ax = rng.normal(size=3); ax /= np.linalg.norm(ax); ang = np.deg2rad(40)
K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
R = np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K
t = np.array([0.3, -0.5, 0.8])
dst = R @ src + t[:, None] + rng.normal(scale=0.005, size=(3, N))
out = rng.choice(N, N // 2, replace=False)
dst[:, out] = rng.uniform(-3, 3, (3, len(out)))
p = teaserpp_python.RobustRegistrationSolver.Params()
p.cbar2 = 1; p.noise_bound = 0.05; p.estimate_scaling = False
p.rotation_estimation_algorithm = teaserpp_python.RobustRegistrationSolver.ROTATION_ESTIMATION_ALGORITHM.GNC_TLS
p.rotation_gnc_factor = 1.4; p.rotation_max_iterations = 100; p.rotation_cost_threshold = 1e-12
s = teaserpp_python.RobustRegistrationSolver(p)
s.solve(src, dst)
sol = s.getSolution()
err = np.degrees(np.arccos(np.clip((np.trace(sol.rotation.T @ R) - 1) / 2, -1, 1)))
terr = np.linalg.norm(sol.translation - t)
print(f"rotation error {err:.4f} deg, translation error {terr:.4f}, file {teaserpp_python.__file__}")
assert err < 1.0, "rotation not recovered"
print("SMOKE TEST OK")
EOF
