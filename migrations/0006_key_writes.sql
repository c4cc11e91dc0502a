-- Whether a key may write (upload, delete, register). User keys write their own tenant's
-- objects; operator keys read every tenant and write nothing unless granted
-- (`admin create-key --operator --grant-write`). Operator keys created before this migration
-- lose their writes: grant them by creating a new key.
ALTER TABLE api_keys ADD COLUMN can_write INTEGER NOT NULL DEFAULT 1;
UPDATE api_keys SET can_write = 0 WHERE role = 'operator';
