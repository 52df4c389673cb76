"""The front end, the top layer: the `testudo` command (cli, commands/), the launcher of
a multi-process run and the bench. Nothing below imports it.
"""
