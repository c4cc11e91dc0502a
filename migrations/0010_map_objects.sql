-- Map geometry may live in an object store (storage.objects): `cloud_object` names the object
-- (NULL: the geometry is `cloud`, as before; `cloud` is empty otherwise), and `cloud_bytes`
-- is the encoded geometry's size wherever it is, for quotas and listings.
ALTER TABLE maps ADD COLUMN cloud_object TEXT;
ALTER TABLE maps ADD COLUMN cloud_bytes INTEGER NOT NULL DEFAULT 0;
UPDATE maps SET cloud_bytes = length(cloud);
CREATE UNIQUE INDEX maps_cloud_object ON maps(cloud_object) WHERE cloud_object IS NOT NULL;
