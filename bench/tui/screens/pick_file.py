"""The file picker: a campaign file chosen in a tree of folders and ``*.toml`` files. Enter (or a
click) on a file picks it, Backspace goes up to the parent folder, Esc cancels. The app's
safety keys are priority bindings: they work here too (Esc stops a running test first)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Vertical
from textual.screen import ModalScreen
from textual.widgets import DirectoryTree, Footer, Static, Tree
from textual.widgets.directory_tree import DirEntry

HINT = "Enter picks a file (a folder opens) · Backspace: parent folder · Esc cancels"


def picker_root(current: str) -> Path:
    """Where the picker opens: the folder of the path in the field if it exists, else
    ``campaigns/`` under the current directory if it exists, else the current directory."""
    if current:
        given = Path(current).expanduser()
        folder = given if given.is_dir() else given.parent
        if folder.is_dir():
            return folder.resolve()
    campaigns = Path("campaigns")
    return (campaigns if campaigns.is_dir() else Path(".")).resolve()


def listed(path: Path) -> bool:
    """Shown in the picker: a folder or a ``*.toml`` file, not hidden (a leading dot)."""
    if path.name.startswith("."):
        return False
    if path.suffix.lower() == ".toml":
        return True
    try:
        return path.is_dir()
    except OSError:  # not ours to read: left out
        return False


class CampaignTree(DirectoryTree):
    """Folders and ``*.toml`` files, hidden ones left out."""

    def filter_paths(self, paths: Iterable[Path]) -> Iterable[Path]:
        return [path for path in paths if listed(path)]


class PickFileScreen(ModalScreen[Path | None]):
    """Dismissed with the file picked, or None (Esc)."""

    BINDINGS: ClassVar[list[BindingType]] = [
        # F12 and Esc for the footer (a modal's footer shows none of the app's keys): the app's
        # priority bindings run first, E-STOP and Stop (Esc cancels when nothing is running)
        Binding("f12", "app.estop", "E-STOP", key_display="F12"),
        Binding("escape", "cancel", "Cancel", key_display="Esc"),
        Binding("backspace", "parent", "Parent folder", key_display="⌫"),
    ]

    def __init__(self, root: Path) -> None:
        super().__init__()
        self.root = root

    def compose(self) -> ComposeResult:
        with Vertical(id="pick-box") as box:
            box.border_title = "Pick a campaign file"
            yield Static(str(self.root), id="pick-root")
            yield Static(HINT, id="pick-hint")
            yield CampaignTree(self.root, id="pick-tree")
            yield Static("", id="pick-file")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one(CampaignTree).focus()

    def on_directory_tree_file_selected(self, event: DirectoryTree.FileSelected) -> None:
        event.stop()
        self.dismiss(event.path)

    def on_tree_node_highlighted(self, event: Tree.NodeHighlighted[DirEntry]) -> None:
        entry = event.node.data
        name = ""
        if entry is not None and event.node is not event.node.tree.root:
            name = entry.path.name + ("/" if event.node.allow_expand else "")
        self.query_one("#pick-file", Static).update(name)

    def action_parent(self) -> None:
        self.root = self.root.parent
        self.query_one(CampaignTree).path = self.root
        self.query_one("#pick-root", Static).update(str(self.root))

    def action_cancel(self) -> None:
        self.dismiss(None)
