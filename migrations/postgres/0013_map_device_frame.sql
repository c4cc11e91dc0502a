-- As migrations/0013_map_device_frame.sql: a map's device frame as JSON, NULL when none.
ALTER TABLE maps ADD COLUMN device_frame TEXT;
