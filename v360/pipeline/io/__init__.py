"""The store's bytes: the file API (local path or fsspec URL, never through a link), whole shard
objects encoded and decoded in numpy (zarr's format), and the temps a killed run left."""
from v360.pipeline.io.files import STATE_DIR, Files, Unparsable, link_problems
from v360.pipeline.io.shards import ShardDecodeError, ShardFormat, content_crc32c, decode_shard, encode_shard
from v360.pipeline.io.sweep import remove_interrupted_temps

__all__ = ["Files", "STATE_DIR", "ShardDecodeError", "ShardFormat", "Unparsable", "content_crc32c", "decode_shard",
           "encode_shard", "link_problems", "remove_interrupted_temps"]
