-- Idempotent uploads: a client's Idempotency-Key per tenant names the one map it stored, so a
-- retried upload (its first answer lost) returns that map instead of storing a second copy.
-- The row goes with its map (ON DELETE CASCADE); a key is free again once its map is deleted.
CREATE TABLE upload_keys (
    tenant_id     TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    key           TEXT NOT NULL,
    map_id        TEXT NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    -- SHA-256 (hex) of the upload's bytes: the same key with other bytes is a conflict.
    body_sha256   TEXT NOT NULL,
    -- JSON array of the automatic-merge job ids of the first upload.
    merge_job_ids TEXT NOT NULL DEFAULT '[]',
    created_at    INTEGER NOT NULL,
    PRIMARY KEY (tenant_id, key)
);
CREATE INDEX upload_keys_map ON upload_keys(map_id);
