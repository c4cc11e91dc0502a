-- As migrations/0012_job_claim_order.sql: the claim sequence number of a job, for claims that
-- serve the tenant served longest ago first.
ALTER TABLE jobs ADD COLUMN claim_seq BIGINT;
CREATE INDEX jobs_claim_seq ON jobs(claim_seq);
CREATE INDEX jobs_tenant_claim_seq ON jobs(tenant_id, claim_seq);
