import os

with open(os.path.join(os.path.dirname(__file__), "version.txt"), encoding="utf-8") as file_handler:
    __version__ = file_handler.read().strip()
