"""The store: arrays by whole shards checked against their markers (vouched), each zarr.json judged
against its declaration (metadata), the object stores' marker cache, the build lock, --verify."""
from v360.pipeline.store.lock import StoreLock
from v360.pipeline.store.store import Store, StoreError, check_writable, is_checksummed
from v360.pipeline.store.verify import verify_store
from v360.pipeline.store.vouched import ShardMismatchError, check_vouched

__all__ = ["ShardMismatchError", "Store", "StoreError", "StoreLock", "check_vouched", "check_writable",
           "is_checksummed", "verify_store"]
