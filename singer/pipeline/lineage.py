"""`singer lineage`: the tree of run records that produced an artifact.

A walk over run records: each record names, per input, the object hash and the key of the
record that produced it. Text (an indented tree), JSON (nested) or Graphviz DOT.
"""

from __future__ import annotations

import json

from singer.pipeline.engine import _flatten
from singer.pipeline.targets import record_name
from singer.store import Store


def lineage_tree(store: Store, record: dict, seen: set[str] | None = None) -> dict:
    seen = set() if seen is None else seen
    key = record["key"]
    node = {
        "stage": record.get("stage"),
        "variant": record.get("variant"),
        "name": record_name(record),
        "key": key,
        "status": record.get("status"),
        "run": record.get("run"),
        "params": record.get("params"),
        "seed": record.get("seed"),
        "code": record.get("code"),
        "files": record.get("file_params") or {},
        "packages": record.get("packages_used") or {},
        "outputs": record.get("outputs"),
        "started": record.get("started"),
        "ended": record.get("ended"),
        "wall_s": record.get("wall_s"),
        "host": record.get("host"),
        "cpu": record.get("cpu"),
        "summary": record.get("summary"),
        "inputs": [],
    }
    repeated = key in seen
    seen.add(key)
    for dep, info in (record.get("inputs") or {}).items():
        producer = store.read_record(info["key"]) if info.get("key") else None
        entry = {"dep": dep, "hash": info.get("hash"), "producer": None}
        if producer is not None and not repeated:
            entry["producer"] = lineage_tree(store, producer, seen)
        elif producer is not None:
            entry["producer"] = {"name": record_name(producer), "key": producer["key"], "repeated": True}
        node["inputs"].append(entry)
    return node


def format_tree(node: dict, indent: str = "") -> list[str]:
    lines = [f"{indent}{node['name']}  key {node['key'][:12]}  {node['status']}  {node.get('ended') or ''}  {node.get('wall_s') or 0:.2f}s"]
    pad = indent + "  "
    lines.append(f"{pad}run     {node['run']}")
    params = _flatten(node.get("params") or {}) if node.get("params") else {}
    if params:
        lines.append(f"{pad}params  " + ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(params.items())))
    lines.append(f"{pad}seed    {node.get('seed')}")
    for path, digest in (node.get("code") or {}).items():
        lines.append(f"{pad}code    {path}  {digest[:12]}")
    for dotted, info in (node.get("files") or {}).items():
        lines.append(f"{pad}file    {dotted}  " + (f"{info['path']}  {info['hash'][:12]}" if info else "null"))
    if node.get("packages"):
        lines.append(f"{pad}imports " + ", ".join(f"{d} {v}" for d, v in node["packages"].items()))
    for name, out in (node.get("outputs") or {}).items():
        lines.append(f"{pad}output  {name}  {out['hash'][:12]}  {out.get('file')}  {out.get('size')} B")
    if node.get("summary"):
        lines.append(f"{pad}summary {json.dumps(node['summary'], sort_keys=True)[:200]}")
    for entry in node["inputs"]:
        lines.append(f"{pad}input   {entry['dep']}  {(entry['hash'] or '')[:12]}")
        producer = entry["producer"]
        if producer is None:
            lines.append(f"{pad}  (producer record not in the store)")
        elif producer.get("repeated"):
            lines.append(f"{pad}  {producer['name']}  key {producer['key'][:12]}  (shown above)")
        else:
            lines.extend(format_tree(producer, pad + "  "))
    return lines


def format_dot(node: dict) -> str:
    lines = ["digraph lineage {", "  rankdir=LR;", '  node [fontname="Helvetica"];']
    done: set[str] = set()

    def visit(n: dict) -> None:
        if n["key"] in done or n.get("repeated"):
            return
        done.add(n["key"])
        lines.append(f'  "s_{n["key"]}" [shape=box, label="{n["name"]}\\n{n["key"][:12]}"];')
        for name, out in (n.get("outputs") or {}).items():
            lines.append(f'  "o_{out["hash"]}" [shape=ellipse, label="{name}\\n{out["hash"][:12]}"];')
            lines.append(f'  "s_{n["key"]}" -> "o_{out["hash"]}";')
        for entry in n["inputs"]:
            lines.append(f'  "o_{entry["hash"]}" -> "s_{n["key"]}" [label="{entry["dep"]}"];')
            if entry["producer"] is not None:
                visit(entry["producer"])

    visit(node)
    lines.append("}")
    return "\n".join(lines)
