-- As migrations/0010_map_objects.sql: map geometry may live in an object store
-- (`cloud_object`, NULL: in `cloud`), `cloud_bytes` its encoded size wherever it is.
ALTER TABLE maps ADD COLUMN cloud_object TEXT;
ALTER TABLE maps ADD COLUMN cloud_bytes BIGINT NOT NULL DEFAULT 0;
UPDATE maps SET cloud_bytes = length(cloud);
CREATE UNIQUE INDEX maps_cloud_object ON maps(cloud_object) WHERE cloud_object IS NOT NULL;
