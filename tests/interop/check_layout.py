"""Checks the Foxglove layout of an annotated MCAP export: the
`foxglove.layout` metadata record, read with the official MCAP reader, holds
a layout that validates against tests/fixtures/lichtblick-layout.schema.json,
whose tree and panels name each other, whose plots and panels read topics the
file has, and which equals the `.layout.json` beside the file. Prints a JSON
summary.

Usage: python3 check_layout.py FILE.mcap
"""

import json
import sys
from pathlib import Path

import jsonschema
from mcap.reader import make_reader

SCHEMA = Path(__file__).resolve().parent.parent / "fixtures" / "lichtblick-layout.schema.json"


def leaves(node):
    if isinstance(node, str):
        return [node]
    return leaves(node["first"]) + leaves(node["second"])


def main(path):
    path = Path(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        records = [m for m in reader.iter_metadata() if m.name == "foxglove.layout"]
        topics = {c.topic for c in reader.get_summary().channels.values()}
    if len(records) != 1:
        raise SystemExit(f"{len(records)} foxglove.layout records")
    layout = json.loads(records[0].metadata["layout"])
    schema = json.loads(SCHEMA.read_text())
    jsonschema.validate(layout, schema)
    for panel_id, panel in layout["configById"].items():
        if not panel_id.startswith("Plot!"):
            continue
        for p in panel["paths"]:
            jsonschema.validate(p, {**schema["$defs"]["plotPath"], "$defs": schema["$defs"]})
    ids = set(layout["configById"])
    tree = leaves(layout["layout"])
    if set(tree) != ids or len(tree) != len(ids):
        raise SystemExit(f"tree {tree} and panels {sorted(ids)} differ")
    read = []
    for panel_id, cfg in layout["configById"].items():
        wanted = [p["value"].split(".")[0] for p in cfg.get("paths", [])]
        if "imageMode" in cfg:
            wanted += [cfg["imageMode"]["imageTopic"], *cfg["imageMode"]["annotations"]]
        if "topicPath" in cfg:
            wanted.append(cfg["topicPath"])
        missing = [t for t in wanted if t not in topics]
        if missing:
            raise SystemExit(f"{panel_id} reads {missing}, not in the file ({sorted(topics)})")
        read += wanted
    sidecar = path.with_name(path.stem + ".layout.json")
    if json.loads(sidecar.read_text()) != layout:
        raise SystemExit(f"{sidecar} differs from the metadata record")
    json.dump({"panels": sorted(p.split("!")[0] for p in ids), "topics_read": sorted(set(read)),
               "name": records[0].metadata.get("name")}, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
