"""Detection of the lead vehicle in the follower's LiDAR: ground removal, clustering, box fit, association, output."""
