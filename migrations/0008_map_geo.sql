-- A map's geo hint (model::merge::georef::GeoHint as JSON: WGS84 position, accuracy, anchor);
-- NULL when the upload had none.
ALTER TABLE maps ADD COLUMN geo TEXT;
