-- The maps a registration job registers, read from its stored request (NULL for an inline
-- cloud), so that jobs can be listed by map without decoding every request; and an index for
-- listing a tenant's jobs newest first.
ALTER TABLE jobs ADD COLUMN source_map_id TEXT
    GENERATED ALWAYS AS (json_extract(CAST(request AS TEXT), '$.source_map_id')) VIRTUAL;
ALTER TABLE jobs ADD COLUMN target_map_id TEXT
    GENERATED ALWAYS AS (json_extract(CAST(request AS TEXT), '$.target_map_id')) VIRTUAL;
CREATE INDEX jobs_tenant_created ON jobs(tenant_id, created_at, id);
