-- Fair claims across tenants: the claim sequence number of a job (1, 2, … in the order jobs
-- were claimed, NULL while never claimed). A free worker takes the next job of the tenant with
-- the fewest running jobs and, among those, the one served longest ago (smallest latest
-- claim_seq), so one tenant's backlog cannot delay another tenant's job behind all of it.
ALTER TABLE jobs ADD COLUMN claim_seq INTEGER;
CREATE INDEX jobs_claim_seq ON jobs(claim_seq);
CREATE INDEX jobs_tenant_claim_seq ON jobs(tenant_id, claim_seq);
