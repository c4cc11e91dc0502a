-- A map's device frame (model::registration::gravity::DeviceFrame as JSON: the up direction in
-- the map's frame, whether its units are metres, and both accuracies); NULL when the upload
-- had none. With both maps' frames a registration estimates only a yaw, a translation and a
-- scale near 1.
ALTER TABLE maps ADD COLUMN device_frame TEXT;
