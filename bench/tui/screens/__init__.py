"""The UI's screens: connect, the console of a live session, replay, and the help and note
dialogs (one screen per module, each with its own .tcss where it has styles)."""
