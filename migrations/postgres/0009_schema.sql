-- colabsfm store on PostgreSQL: the schema the SQLite migrations 0001–0009 (one folder up)
-- build, in one step, under the same version number, so that a later migration is numbered
-- alike for both backends. Times are milliseconds since the Unix epoch; integers are BIGINT
-- (the store reads them as i64), flags BOOLEAN, blobs BYTEA. Only descriptor-free geometry is
-- stored: no image names, keypoints or descriptors.

CREATE TABLE tenants (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    created_at  BIGINT NOT NULL
);

-- API keys are stored as the hex SHA-256 of the key; the key itself is shown once at creation.
CREATE TABLE api_keys (
    key_hash    TEXT PRIMARY KEY,
    tenant_id   TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    role        TEXT NOT NULL CHECK (role IN ('user', 'operator')),
    label       TEXT NOT NULL DEFAULT '',
    created_at  BIGINT NOT NULL,
    revoked     BOOLEAN NOT NULL DEFAULT FALSE,
    id          TEXT UNIQUE,
    expires_at  BIGINT,
    can_write   BOOLEAN NOT NULL DEFAULT TRUE,
    -- Insertion order (SQLite's rowid), for listing keys created in the same millisecond.
    ord         BIGSERIAL
);
CREATE INDEX api_keys_tenant ON api_keys(tenant_id);

-- Map sequence numbers: unique and increasing across every tenant (SQLite takes MAX + 1
-- under its write lock; concurrent PostgreSQL transactions draw from this sequence).
CREATE SEQUENCE map_seq;

-- A map: geometry blob (see server/src/store/codec.rs) and the prepared cache.
CREATE TABLE maps (
    id               TEXT PRIMARY KEY,
    tenant_id        TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    seq              BIGINT NOT NULL,
    name             TEXT NOT NULL,
    format           TEXT NOT NULL,
    num_points       BIGINT NOT NULL,
    num_viewpoints   BIGINT NOT NULL,
    has_normals      BOOLEAN NOT NULL,
    created_at       BIGINT NOT NULL,
    cloud            BYTEA NOT NULL,
    descriptor       TEXT NOT NULL,
    prepared         BYTEA,
    prepared_options TEXT,
    labels           TEXT NOT NULL DEFAULT '{}',
    geo              TEXT
);
CREATE INDEX maps_tenant ON maps(tenant_id, seq);

CREATE TABLE registrations (
    id               TEXT PRIMARY KEY,
    tenant_id        TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    source_map_id    TEXT REFERENCES maps(id) ON DELETE CASCADE,
    target_map_id    TEXT REFERENCES maps(id) ON DELETE CASCADE,
    origin           TEXT NOT NULL,
    mode             TEXT NOT NULL,
    method           TEXT NOT NULL,
    model_version    TEXT NOT NULL,
    scale            DOUBLE PRECISION NOT NULL,
    qw               DOUBLE PRECISION NOT NULL,
    qx               DOUBLE PRECISION NOT NULL,
    qy               DOUBLE PRECISION NOT NULL,
    qz               DOUBLE PRECISION NOT NULL,
    tx               DOUBLE PRECISION NOT NULL,
    ty               DOUBLE PRECISION NOT NULL,
    tz               DOUBLE PRECISION NOT NULL,
    correspondences  BIGINT NOT NULL,
    inliers          BIGINT NOT NULL,
    inlier_ratio     DOUBLE PRECISION NOT NULL,
    overlap          DOUBLE PRECISION NOT NULL,
    accepted         BOOLEAN NOT NULL,
    reason           TEXT NOT NULL,
    source_points    BIGINT NOT NULL,
    target_points    BIGINT NOT NULL,
    timings          TEXT NOT NULL,
    created_at       BIGINT NOT NULL,
    candidates       TEXT NOT NULL DEFAULT '[]',
    score            DOUBLE PRECISION NOT NULL DEFAULT 0,
    tentative        BOOLEAN NOT NULL DEFAULT FALSE
);
CREATE INDEX registrations_tenant ON registrations(tenant_id, accepted);
CREATE INDEX registrations_source ON registrations(source_map_id);
CREATE INDEX registrations_target ON registrations(target_map_id);

-- Persistent job queue: queued -> running (lease_until) -> done | failed. source_map_id and
-- target_map_id are read from the request when the job is inserted (SQLite generates them;
-- PostgreSQL cannot, because decoding BYTEA as text is not an immutable expression).
CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    tenant_id        TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    kind             TEXT NOT NULL,
    state            TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed')),
    request          BYTEA NOT NULL,
    attempts         BIGINT NOT NULL DEFAULT 0,
    max_attempts     BIGINT NOT NULL,
    lease_until      BIGINT,
    error            TEXT NOT NULL DEFAULT '',
    registration_id  TEXT,
    created_at       BIGINT NOT NULL,
    updated_at       BIGINT NOT NULL,
    source_map_id    TEXT,
    target_map_id    TEXT
);
CREATE INDEX jobs_state ON jobs(state, created_at);
CREATE INDEX jobs_tenant_created ON jobs(tenant_id, created_at, id);

-- Inline clouds of a registration job (slot 0 = source, 1 = target), codec as maps.cloud.
CREATE TABLE job_clouds (
    job_id  TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    slot    BIGINT NOT NULL,
    cloud   BYTEA NOT NULL,
    PRIMARY KEY (job_id, slot)
);

CREATE TABLE upload_keys (
    tenant_id     TEXT NOT NULL REFERENCES tenants(id) ON DELETE CASCADE,
    key           TEXT NOT NULL,
    map_id        TEXT NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    body_sha256   TEXT NOT NULL,
    merge_job_ids TEXT NOT NULL DEFAULT '[]',
    created_at    BIGINT NOT NULL,
    PRIMARY KEY (tenant_id, key)
);
CREATE INDEX upload_keys_map ON upload_keys(map_id);
