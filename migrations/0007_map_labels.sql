-- Labels on maps: a JSON object of string keys to string values (`app/maps.rs` checks their
-- shape), set at upload and by UpdateMap / PATCH /maps/{id}; maps stored before have none.
ALTER TABLE maps ADD COLUMN labels TEXT NOT NULL DEFAULT '{}';
