-- API keys get a public id (shown by `admin list-keys`, used by `admin revoke-key`, never a
-- secret) and an optional expiry (milliseconds since the Unix epoch; NULL: never).
-- Keys created before this migration get an id derived from their hash.
ALTER TABLE api_keys ADD COLUMN id TEXT;
ALTER TABLE api_keys ADD COLUMN expires_at INTEGER;
UPDATE api_keys SET id = 'key_' || substr(key_hash, 1, 16) WHERE id IS NULL;
CREATE UNIQUE INDEX api_keys_id ON api_keys(id);
