#!/usr/bin/env bash
# Put an unpacked BOFR Inspect bundle on a Linux desktop, for one user, in place:
# bofr and bofr-gui on PATH (symlinks in PREFIX/bin), the menu entry and the icons.
# Shipped at the top of the bundle folder as install.sh; run it from there:
#   ./install.sh [--prefix ~/.local]      ./install.sh --uninstall [--prefix ~/.local]
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
PREFIX="$HOME/.local"; MODE=install
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) PREFIX="$2"; shift 2 ;;
    --uninstall) MODE=uninstall; shift ;;
    -h|--help) sed -n '2,5p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
APPS="$PREFIX/share/applications"; ICONS="$PREFIX/share/icons/hicolor"
if [ "$MODE" = uninstall ]; then
  rm -f "$PREFIX/bin/bofr" "$PREFIX/bin/bofr-gui" "$APPS/bofr-inspect.desktop"
  rm -f "$ICONS"/*/apps/bofr-inspect.png "$ICONS/scalable/apps/bofr-inspect.svg"
  echo "removed BOFR Inspect's links, menu entry and icons from $PREFIX"
  exit 0
fi
[ -x "$HERE/bofr-gui" ] || { echo "install.sh: $HERE/bofr-gui is missing: run me from the bundle folder" >&2; exit 1; }
mkdir -p "$PREFIX/bin" "$APPS"
ln -sf "$HERE/bofr" "$PREFIX/bin/bofr"
ln -sf "$HERE/bofr-gui" "$PREFIX/bin/bofr-gui"
(cd "$HERE/share/icons/hicolor" && find . -name 'bofr-inspect.*' -print0) | while IFS= read -r -d '' f; do
  mkdir -p "$ICONS/$(dirname "$f")"; cp "$HERE/share/icons/hicolor/$f" "$ICONS/$f"
done
# the menu entry starts this very bundle, wherever it was unpacked
sed -e "s|^Exec=bofr-gui|Exec=\"$HERE/bofr-gui\"|" -e "s|^TryExec=bofr-gui|TryExec=$HERE/bofr-gui|" \
  "$HERE/share/applications/bofr-inspect.desktop" > "$APPS/bofr-inspect.desktop"
command -v update-desktop-database >/dev/null && update-desktop-database -q "$APPS" || true
command -v gtk-update-icon-cache >/dev/null && gtk-update-icon-cache -q -t "$ICONS" 2>/dev/null || true
echo "installed: $PREFIX/bin/bofr, $PREFIX/bin/bofr-gui, $APPS/bofr-inspect.desktop (menu: BOFR Inspect)"
