"""`OUT/{split}.wids.json`: the shard list of a split's tars, in the format the `wids` package reads.

`wids.ShardListDataset("OUT/train.wids.json")` then indexes the split's samples at random, across shards, by the
sample counts the list gives. The format is wids' own (`wids_index.py` writes it, `wids_specs.py` reads it):
`__kind__: wids-shard-index-v1`, `wids_version: 1`, and `shardlist`, one `{url, nsamples, filesize}` per tar, in shard
order. A url is relative (`wds/train-000000.tar`): wids resolves it against the list's own location, so the list
stays right when OUT is copied, moved or published under a URL.
"""

from __future__ import annotations

import typing
from collections.abc import Iterable
from pathlib import Path

from mpi_data.io import write_json_atomic
from mpi_data.records import Split

KIND = "wids-shard-index-v1"
VERSION = 1
SUFFIX = ".wids.json"


def shard_list_name(split: str) -> str:
    """The top-level name in OUT of a split's shard list."""
    return f"{split}{SUFFIX}"


SHARD_LISTS = tuple(shard_list_name(s) for s in typing.get_args(Split))  # every name one may have in OUT


def _field(shard, name: str):
    return shard[name] if isinstance(shard, dict) else getattr(shard, name)


def shard_lists(shards: Iterable) -> dict[str, dict]:
    """{split: its shard list} for the WebDataset shards among `shards` (`ShardInfo`s, `ShardEntry`s or index dicts),
    splits and shards in the order given; splits without tars have none."""
    lists: dict[str, dict] = {}
    for s in shards:
        if _field(s, "format") != "wds":
            continue
        split = _field(s, "split")
        entry = {"url": _field(s, "file"), "nsamples": _field(s, "samples"), "filesize": _field(s, "bytes")}
        lists.setdefault(split, {"__kind__": KIND, "wids_version": VERSION, "name": split, "shardlist": []})
        lists[split]["shardlist"].append(entry)
    return lists


def write_shard_lists(out: Path, shards: Iterable) -> dict[str, str]:
    """Write OUT's shard list of each split with tars; {split: file name}, what the index lists as `shard_lists`."""
    names = {}
    for split, body in shard_lists(shards).items():
        names[split] = shard_list_name(split)
        write_json_atomic(Path(out) / names[split], body)
    return names
