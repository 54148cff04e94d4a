import os
import sys

# tests/npref.py and friends are imported as plain modules.
sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("MPLBACKEND", "Agg")
