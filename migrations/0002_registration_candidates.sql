-- Hybrid registrations record each matcher's outcome (JSON array of
-- {method, score, fitness, inliers, error, kept}); '[]' for single-matcher registrations
-- and for every registration stored before this migration.
ALTER TABLE registrations ADD COLUMN candidates TEXT NOT NULL DEFAULT '[]';
