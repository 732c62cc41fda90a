-- Georeferencing (SQLite migration 0004): a site's WGS84 origin, the point at (0, 0) of its local
-- east-north frame. NULL for a site in a frame of its own.

ALTER TABLE sites ADD COLUMN origin_lat_deg DOUBLE PRECISION;
ALTER TABLE sites ADD COLUMN origin_lon_deg DOUBLE PRECISION;
