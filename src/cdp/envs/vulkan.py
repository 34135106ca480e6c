"""Find a Vulkan device for SAPIEN before it is imported, or say in one line how to get one.

SAPIEN (ManiSkill3's simulator) needs a Vulkan device even for state observations. On a
machine without a GPU that is Mesa's lavapipe, a CPU Vulkan driver; Debian bookworm's own
lavapipe (Mesa 22) is too old for SAPIEN 3, so ``make vulkan`` (``tools/setup_vulkan.sh``)
unpacks Mesa 25's into the project's ``.gl/`` folder without touching the system.
:func:`ensure_vulkan` points the Vulkan loader at that driver, so there is nothing to export.

Where the driver is looked for, first found wins:

1. ``VK_ICD_FILENAMES`` / ``VK_DRIVER_FILES`` already set by the user (left alone);
2. ``$CDP_VULKAN_DIR/icd.json``;
3. ``.gl/icd.json`` in the source tree this package was installed from (``pip install -e``);
4. ``~/.cache/cdp/vulkan/icd.json``;
5. the system's drivers (``/usr/share/vulkan/icd.d``, an NVIDIA driver), used as they are.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

__all__ = ["VulkanUnavailable", "ensure_vulkan", "find_icd", "import_sapien"]

FIX = "run `make vulkan` in the cdp source tree (or `bash tools/setup_vulkan.sh DIR` and set CDP_VULKAN_DIR=DIR)"


class VulkanUnavailable(RuntimeError):
    """No Vulkan device: SAPIEN cannot build a scene, not even for state observations."""


def _candidates():
    if os.environ.get("CDP_VULKAN_DIR"):
        folder = Path(os.environ["CDP_VULKAN_DIR"])
        if not folder.is_dir():
            raise VulkanUnavailable(f"CDP_VULKAN_DIR={folder} is not a folder; {FIX}")
        if not (folder / "icd.json").is_file():
            raise VulkanUnavailable(f"CDP_VULKAN_DIR={folder} holds no icd.json; {FIX}")
        yield folder / "icd.json"
    yield Path(__file__).resolve().parents[3] / ".gl" / "icd.json"
    yield Path.home() / ".cache" / "cdp" / "vulkan" / "icd.json"


def find_icd() -> Path | None:
    """The lavapipe manifest that ``make vulkan`` wrote, or None."""
    for path in _candidates():
        if path.is_file():
            return path
    return None


def ensure_vulkan() -> str:
    """Point the Vulkan loader at a driver (call before importing sapien); returns where it points."""
    for var in ("VK_ICD_FILENAMES", "VK_DRIVER_FILES"):
        if os.environ.get(var):
            return os.environ[var]
    icd = find_icd()
    if icd is not None:
        os.environ["VK_ICD_FILENAMES"] = str(icd)
        return str(icd)
    return "system"


_CHECKED = False


def import_sapien():
    """``import sapien`` with a Vulkan device found, or :class:`VulkanUnavailable` in one line.

    SAPIEN only notices a missing device when the first scene is built, deep in a traceback
    ("failed to find a rendering device"); building one tiny render system here turns that
    into a message that names the fix.
    """
    global _CHECKED
    where = ensure_vulkan()
    with warnings.catch_warnings():
        # Without a system libvulkan SAPIEN falls back to the loader it ships, which is what we want.
        warnings.filterwarnings("ignore", message="Failed to find system libvulkan")
        import sapien
    if not _CHECKED:
        try:
            sapien.render.RenderSystem()
        except RuntimeError as err:
            raise VulkanUnavailable(
                f"no Vulkan device found for SAPIEN/ManiSkill3 (driver: {where}; {err}); {FIX}") from None
        _CHECKED = True
    return sapien
