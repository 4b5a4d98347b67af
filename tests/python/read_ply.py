"""Reads a PLY with plyfile (an independent reader) and prints vertex/face counts as JSON."""
import json
import sys

from plyfile import PlyData

ply = PlyData.read(sys.argv[1])
names = [e.name for e in ply.elements]
out = {"format": ply.text and "ascii" or ply.byte_order, "vertices": len(ply["vertex"]),
       "properties": [p.name for p in ply["vertex"].properties]}
if "face" in names:
    out["faces"] = len(ply["face"])
out["filled"] = int((ply["vertex"]["filled"].astype("int64") != 0).sum())
json.dump(out, sys.stdout)
