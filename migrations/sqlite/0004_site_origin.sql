-- Georeferencing: a site's WGS84 origin, the point at (0, 0) of its local east-north frame
-- (metres east and north on the tangent plane there). NULL for a site in a frame of its own.

ALTER TABLE sites ADD COLUMN origin_lat_deg REAL;
ALTER TABLE sites ADD COLUMN origin_lon_deg REAL;
