-- The merge confidence of a registration (model::merge::confidence: the probability that its
-- pose is right, from its evidence; the gate's merge.min_confidence and the graph's edge
-- weight) and that evidence as JSON (model::merge::evidence::Evidence). Rows stored before
-- this migration get confidence 0 and evidence '{}': their accepted and tentative flags stand,
-- and the graph weighs them by their score.
ALTER TABLE registrations ADD COLUMN confidence REAL NOT NULL DEFAULT 0;
ALTER TABLE registrations ADD COLUMN evidence TEXT NOT NULL DEFAULT '{}';
