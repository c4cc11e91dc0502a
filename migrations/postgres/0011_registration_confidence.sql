-- As migrations/0011_registration_confidence.sql: the merge confidence of a registration and
-- its evidence as JSON; earlier rows get 0 and '{}' and are weighed by their score.
ALTER TABLE registrations ADD COLUMN confidence DOUBLE PRECISION NOT NULL DEFAULT 0;
ALTER TABLE registrations ADD COLUMN evidence TEXT NOT NULL DEFAULT '{}';
