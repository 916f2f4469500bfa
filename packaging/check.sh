#!/usr/bin/env bash
# Packaging check: the wheel and the desktop bundle work as a user gets them.
#
#   bash packaging/check.sh [--screenshot PATH]      (about 5 minutes on 2 cores)
#
# 1. python -m build: sdist + wheel (wheel built from the sdist), into WORK/dist
# 2. the wheel holds the demo case and the icons; a fresh venv gets it with
#    [all] (not editable); from outside the source tree: bofr --version,
#    bofr demo -o OUT --report, and bofr-gui opening the demo under Xvfb
# 3. PyInstaller builds the bundle from that venv (packaging/bofr-inspect.spec)
# 4. the bundle holds every resource and native library (ldd finds every
#    dependency but the known optional ones), its bofr demo works, and its
#    bofr-gui, under Xvfb, opens the demo case, runs it to the end and saves a
#    screenshot (WORK/bundle-screenshot.png, or PATH)
# Any failure stops the check with a non-zero exit code. Needs python3 (venv),
# xvfb-run and ldd (scripts/setup.sh installs the system packages), and PyPI.
# WORK is BOFR_CHECK_DIR or a new /tmp/bofr-check.XXXXXX; it is kept for a look.
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
SHOT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --screenshot) SHOT="$(realpath -m "$2")"; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "check.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
WORK="${BOFR_CHECK_DIR:-$(mktemp -d /tmp/bofr-check.XXXXXX)}"
mkdir -p "$WORK"; WORK="$(cd "$WORK" && pwd)"
rm -rf "$WORK"/{venv,src,dist,bundle,pyi-build,wheel-demo,bundle-demo,config,*.log,*.png,*.txt}
SHOT="${SHOT:-$WORK/bundle-screenshot.png}"
export XDG_CONFIG_HOME="$WORK/config"  # the GUI's remembered settings stay out of the user's
export PIP_DISABLE_PIP_VERSION_CHECK=1
XVFB=(xvfb-run -a -s "-screen 0 1600x1000x24")
T0=$SECONDS
step() { echo; echo "== [$((SECONDS - T0)) s] $*"; }
fail() { echo "check.sh: FAILED: $*" >&2; exit 1; }
need_file() { [ -e "$1" ] || fail "missing: $1"; }
for tool in python3 xvfb-run ldd; do command -v "$tool" >/dev/null || fail "$tool is not installed"; done

step "throwaway venv $WORK/venv, python -m build on a copy of what a clone would hold"
python3 -m venv "$WORK/venv"
PY="$WORK/venv/bin/python"
"$PY" -m pip install -q --upgrade pip build
SRC="$WORK/src"; rm -rf "$SRC"; mkdir -p "$SRC"
if git -C "$REPO" rev-parse --git-dir >/dev/null 2>&1; then  # tracked and new files, not the git-ignored ones
  git -C "$REPO" ls-files -z -co --exclude-standard \
    | (cd "$REPO" && tar -c --null -T - --ignore-failed-read -f - 2>/dev/null) | tar -x -C "$SRC"
else
  (cd "$REPO" && tar -c --exclude=.venv --exclude=build --exclude=dist --exclude='*.egg-info' -f - .) | tar -x -C "$SRC"
fi
t=$SECONDS
"$PY" -m build --outdir "$WORK/dist" "$SRC" > "$WORK/build.log" 2>&1 || { tail -30 "$WORK/build.log"; fail "python -m build"; }
WHEEL="$(ls "$WORK"/dist/bofr_inspect-*-py3-none-any.whl)"; SDIST="$(ls "$WORK"/dist/bofr_inspect-*.tar.gz)"
echo "built in $((SECONDS - t)) s: $(basename "$SDIST") ($(du -h "$SDIST" | cut -f1)), $(basename "$WHEEL") ($(du -h "$WHEEL" | cut -f1))"

step "the wheel and the sdist hold the demo case and the icons"
"$PY" - "$WHEEL" "$SDIST" <<'EOF'
import sys, tarfile, zipfile
wheel, sdist = sys.argv[1:]
need = [f"bofr_core/data/demo/{n}" for n in ("cad.ply", "scan.ply", "truth.json", "zones.json")]
need += [f"app/icons/bofr-inspect-{s}.png" for s in (16, 24, 32, 48, 64, 128, 256)] + ["app/icons/bofr-inspect.svg"]
have_w = set(zipfile.ZipFile(wheel).namelist())
have_s = {n.split("/", 1)[1] for n in tarfile.open(sdist).getnames() if "/" in n}
missing = [f"wheel: {n}" for n in need if n not in have_w] + [f"sdist: {n}" for n in need if n not in have_s]
if missing:
    sys.exit("missing " + ", ".join(missing))
print(f"ok: {len(need)} resources in each; wheel has {len(have_w)} files")
EOF

step "pip install the wheel (not editable) with [all]"
t=$SECONDS
"$PY" -m pip install -q "$WHEEL[all]" > "$WORK/pip.log" 2>&1 || { tail -30 "$WORK/pip.log"; fail "pip install $WHEEL[all]"; }
echo "installed in $((SECONDS - t)) s"
cd "$WORK"  # never the source tree: everything below must come from the installed package
"$PY" -c "import bofr_core, app; assert '$REPO' not in bofr_core.__file__ + app.__file__, 'imports the source tree'"
VERSION="$("$WORK/venv/bin/bofr" --version)"
echo "$VERSION (bofr-gui: $("$WORK/venv/bin/bofr-gui" --version))"
[ "${VERSION#bofr }" = "$("$WORK/venv/bin/bofr-gui" --version | sed 's/^bofr-gui //')" ] || fail "bofr and bofr-gui disagree on the version"

step "installed: bofr demo -o wheel-demo --report"
t=$SECONDS
"$WORK/venv/bin/bofr" demo -o "$WORK/wheel-demo" --report --quiet > "$WORK/wheel-demo.log" 2>&1 \
  || { tail -30 "$WORK/wheel-demo.log"; fail "installed bofr demo"; }
for f in registered.ply result.json members.npz report.pdf report.html deviations.csv; do need_file "$WORK/wheel-demo/$f"; done
echo "ok in $((SECONDS - t)) s"

step "installed: bofr-gui opens the demo case under Xvfb"
"${XVFB[@]}" "$WORK/venv/bin/bofr-gui" --demo --screenshot "$WORK/wheel-gui.png" --quit > "$WORK/wheel-gui.log" 2>&1 \
  || { cat "$WORK/wheel-gui.log"; fail "installed bofr-gui"; }
need_file "$WORK/wheel-gui.png"

step "PyInstaller bundle (packaging/bofr-inspect.spec)"
"$PY" -m pip install -q pyinstaller > "$WORK/pip-pyinstaller.log" 2>&1 || { tail "$WORK/pip-pyinstaller.log"; fail "pip install pyinstaller"; }
t=$SECONDS
"$WORK/venv/bin/pyinstaller" --noconfirm --log-level WARN --distpath "$WORK/bundle" --workpath "$WORK/pyi-build" \
  "$REPO/packaging/bofr-inspect.spec" > "$WORK/pyinstaller.log" 2>&1 || { tail -40 "$WORK/pyinstaller.log"; fail "pyinstaller"; }
B="$WORK/bundle/bofr-inspect"
echo "built in $((SECONDS - t)) s: $B ($(du -sh "$B" | cut -f1))"

step "the bundle holds the programs, the resources and the native libraries"
for f in bofr bofr-gui install.sh share/applications/bofr-inspect.desktop \
         share/icons/hicolor/256x256/apps/bofr-inspect.png share/icons/hicolor/scalable/apps/bofr-inspect.svg \
         _internal/bofr_core/data/demo/{cad.ply,scan.ply,truth.json,zones.json} \
         _internal/app/icons/bofr-inspect-{16,32,48,256}.png \
         _internal/PySide6/Qt/plugins/platforms/libqxcb.so _internal/PySide6/Qt/plugins/xcbglintegrations/libqxcb-glx-integration.so; do
  need_file "$B/$f"
done
ls "$B"/_internal/PyNomad*.so >/dev/null 2>&1 || fail "PyNomad (NOMAD) is missing"
ls "$B"/_internal/fast_simplification/_simplify*.so >/dev/null 2>&1 || fail "fast-simplification's extension is missing"
ls "$B"/_internal/libgmsh.so* >/dev/null 2>&1 || fail "gmsh's library (STEP/IGES) is missing"
ls "$B"/_internal/vtkmodules/libvtkRenderingOpenGL2*.so* >/dev/null 2>&1 || fail "VTK's OpenGL renderer is missing"
if command -v desktop-file-validate >/dev/null; then desktop-file-validate "$B/share/applications/bofr-inspect.desktop"; fi
# Every dependency of every bundled library must resolve inside the bundle or on
# the system, except those of plugins for other desktops: Wayland (libwayland-*)
# and the GTK theme (libgtk-3, libgdk-3); they are found where those run.
LIBDIRS="$(find "$B/_internal" -name '*.so*' -printf '%h\n' | sort -u | paste -sd:)"
find "$B" -type f \( -name '*.so*' -o -name bofr -o -name bofr-gui \) -print0 \
  | LD_LIBRARY_PATH="$LIBDIRS" xargs -0 -n 64 ldd 2>/dev/null | grep 'not found' | sort -u > "$WORK/ldd-missing.txt" || true
grep -v -E '^\s*lib(wayland-[a-z]+|gtk-3|gdk-3)\.so' "$WORK/ldd-missing.txt" > "$WORK/ldd-bad.txt" || true
[ -s "$WORK/ldd-bad.txt" ] && { cat "$WORK/ldd-bad.txt"; fail "libraries that nothing provides (ldd)"; }
echo "ok; optional libraries not found: $(awk '{print $1}' "$WORK/ldd-missing.txt" | paste -sd' ')"

step "bundle: bofr --version, bofr demo -o bundle-demo --report"
[ "$("$B/bofr" --version)" = "$VERSION" ] || fail "the bundle's version differs from the wheel's"
t=$SECONDS
"$B/bofr" demo -o "$WORK/bundle-demo" --report --quiet > "$WORK/bundle-demo.log" 2>&1 \
  || { tail -30 "$WORK/bundle-demo.log"; fail "bundled bofr demo"; }
for f in registered.ply result.json report.pdf report.html deviations.csv; do need_file "$WORK/bundle-demo/$f"; done
cmp -s "$WORK/wheel-demo/registered.ply" "$WORK/bundle-demo/registered.ply" || fail "the bundle's result differs from the wheel's"
echo "ok in $((SECONDS - t)) s, registered.ply identical to the wheel's"

step "bundle: bofr-gui under Xvfb opens the demo case, runs it, saves a screenshot"
t=$SECONDS
rm -f "$SHOT"
rc=0
"${XVFB[@]}" timeout 600 "$B/bofr-gui" --demo --run --screenshot "$SHOT" --quit > "$WORK/bundle-gui.log" 2>&1 || rc=$?
[ "$rc" -eq 0 ] || { cat "$WORK/bundle-gui.log"; fail "bundled bofr-gui: exit code $rc (1: the run did not finish)"; }
if grep -E -i 'Traceback|No module named|cannot open shared object|Could not load the Qt platform|FileNotFoundError' \
     "$WORK/bundle-gui.log"; then fail "the bundled GUI reported a missing library or resource ($WORK/bundle-gui.log)"; fi
need_file "$SHOT"
[ "$(stat -c %s "$SHOT")" -gt 20000 ] || fail "the screenshot $SHOT is nearly empty"
echo "ok in $((SECONDS - t)) s: $SHOT"

echo
echo "packaging check passed in $((SECONDS - T0)) s: wheel $(du -h "$WHEEL" | cut -f1), bundle $(du -sh "$B" | cut -f1) ($B)"
