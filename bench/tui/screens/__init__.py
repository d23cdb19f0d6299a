"""The UI's screens: connect, the console of a live session, replay, and the help, note and
file-picker dialogs (one screen per module, each with its own .tcss where it has styles)."""
