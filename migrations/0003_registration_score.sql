-- The gate's confidence: the two-way overlap score of the registration's transform
-- (model::registration::pipeline::Registration::score), and whether the gate found it only
-- tentative (failed merge.min_score alone, at least merge.min_cycle_score: a graph edge only
-- when a consistent triangle supports it). Rows stored before this migration get score 0 and
-- tentative 0: their accepted flag stands, with the lowest edge weight.
ALTER TABLE registrations ADD COLUMN score REAL NOT NULL DEFAULT 0;
ALTER TABLE registrations ADD COLUMN tentative BOOLEAN NOT NULL DEFAULT 0;
