//! Writing one scene-step's tokens: the nearest agents, lane chunks and stop lines in the ego frame, with their signal states.

use super::map;
use super::nearest::Nearest;
use super::{
    AGENT_FEATURES, EgoFrame, GreenResolution, HarmonizeConfig, Harmonizer, Kinematics, MAX_NEIGHBORS, MAX_PEDESTRIANS, MAX_POLYLINES,
    MAX_STOP_LINES, NEIGHBOR_TOKEN, POSE_FEATURES, Pose, SIGNAL_STATES, SceneTokens,
};
use crate::data::{AgentClass, CanonicalSignal};

impl<'a> Harmonizer<'a> {
    pub(super) fn write_scene(&self, out: &mut SceneTokens, pose: Pose, step: i64, t_s: f64, ego: Option<usize>) {
        let frame = EgoFrame::new(pose);
        self.write_agents(out, frame, step, ego);
        self.write_lanes(out, frame);
        self.write_stop_lines(out, frame, t_s);
    }

    /// The members of step `step` and their positions, sorted by x.
    fn frame(&self, step: i64) -> (&[(u32, u32)], &[[f64; 2]]) {
        let k = step - self.first_step;
        if k < 0 || k as usize + 1 >= self.frame_offsets.len() {
            return (&[], &[]);
        }
        let (a, b) = (self.frame_offsets[k as usize] as usize, self.frame_offsets[k as usize + 1] as usize);
        (&self.frame_members[a..b], &self.frame_xy[a..b])
    }

    fn write_agents(&self, out: &mut SceneTokens, pose: EgoFrame, step: i64, ego: Option<usize>) {
        let radius = self.config.neighbor_radius_m;
        let r2 = radius.powi(2);
        let mut vehicles = Nearest::<MAX_NEIGHBORS>::new();
        let mut pedestrians = Nearest::<MAX_PEDESTRIANS>::new();
        let (members, xy) = self.frame(step);
        // The x-window is a millimetre wider than the radius, so rounding at its edges can only
        // let in members that the exact distance test below then decides on.
        let (x_lo, x_hi) = (pose.x_m - radius - 1e-3, pose.x_m + radius + 1e-3);
        let first = xy.partition_point(|p| p[0] < x_lo);
        // Items are (track, member index): a track is in a step once, so ties still order by
        // track, and the member index finds the position again without the sample.
        for (k, (&(ti, _), p)) in members.iter().zip(xy).enumerate().skip(first) {
            if p[0] > x_hi {
                break;
            }
            if Some(ti as usize) == ego {
                continue;
            }
            let d2 = (p[0] - pose.x_m).powi(2) + (p[1] - pose.y_m).powi(2);
            if d2 > r2 {
                continue;
            }
            if self.recording.tracks[ti as usize].class.is_vehicle() {
                vehicles.offer(d2, (ti, k as u32));
            } else {
                pedestrians.offer(d2, (ti, k as u32));
            }
        }
        for (slot, &(ti, k)) in vehicles.sorted().iter().enumerate() {
            let (sample, p) = (members[k as usize].1 as usize, xy[k as usize]);
            self.write_agent(&mut out.neighbors[slot], pose, ti as usize, sample, p);
            out.neighbor_mask[slot] = true;
        }
        for (slot, &(ti, k)) in pedestrians.sorted().iter().enumerate() {
            let (sample, p) = (members[k as usize].1 as usize, xy[k as usize]);
            self.write_agent(&mut out.pedestrians[slot], pose, ti as usize, sample, p);
            out.pedestrian_mask[slot] = true;
        }
    }

    /// The token of `track` at `sample`, whose position is `p`.
    fn write_agent(&self, token: &mut [f32; NEIGHBOR_TOKEN], pose: EgoFrame, track: usize, sample: usize, p: [f64; 2]) {
        let k = self.kinematics[track][sample];
        let (lx, ly) = pose.to_local(p[0], p[1]);
        let scale = self.config.position_scale_m;
        let (sin, cos) = if k.heading_valid { pose.relative_direction(k.heading_unit) } else { (0.0, 0.0) };
        token[..POSE_FEATURES].copy_from_slice(&[(lx / scale) as f32, (ly / scale) as f32, sin as f32, cos as f32]);
        let descriptor: &mut [f32; AGENT_FEATURES] = (&mut token[POSE_FEATURES..]).try_into().expect("descriptor width");
        write_agent_descriptor(descriptor, self.recording.tracks[track].class, &k, &self.config);
    }

    fn write_lanes(&self, out: &mut SceneTokens, pose: EgoFrame) {
        let radius = self.config.map_radius_m;
        let r2 = radius * radius;
        let here = [pose.x_m, pose.y_m];
        let mut nearest = Nearest::<MAX_POLYLINES>::new();
        debug_assert!(radius <= self.map.radius_m, "the map's grid was built for a smaller radius");
        for item in self.map.grid.candidates(here) {
            let ci = item.chunk;
            let (cx, cy) = (item.center[0] - pose.x_m, item.center[1] - pose.y_m);
            let c2 = cx * cx + cy * cy;
            let (outer, inner) = (radius + item.reach_m, radius - item.reach_m);
            if c2 > outer * outer || nearest.rejects(c2, (ci, 0)) {
                continue;
            }
            // Wholly inside the radius needs no segment distances; straddling it does.
            let chunk = &self.map.chunks[ci as usize];
            let inside = (inner > 0.0 && c2 <= inner * inner)
                || (0..chunk.segments).any(|k| map::dist2_to_segment(here, chunk.points[k], chunk.points[k + 1]) <= r2);
            // Rank by distance to the chunk's centre: the nearest-point distance ties exactly
            // between consecutive chunks that share an end point, and a tie would let rounding
            // decide the token order.
            if inside {
                nearest.offer(c2, (ci, 0));
            }
        }
        let scale = self.config.position_scale_m;
        for (slot, &(ci, _)) in nearest.sorted().iter().enumerate() {
            let chunk = &self.map.chunks[ci as usize];
            for k in 0..chunk.segments {
                let a = chunk.points[k];
                let (lx, ly) = pose.to_local(a[0], a[1]);
                let (sin, cos) = pose.relative_direction(chunk.directions[k]);
                let token = &mut out.lanes[slot][k];
                token[..5].copy_from_slice(&[
                    (lx / scale) as f32,
                    (ly / scale) as f32,
                    sin as f32,
                    cos as f32,
                    (chunk.lengths_m[k] / scale) as f32,
                ]);
                token[5 + chunk.turn_index] = 1.0;
                out.lane_mask[slot][k] = true;
            }
        }
    }

    fn write_stop_lines(&self, out: &mut SceneTokens, pose: EgoFrame, t_s: f64) {
        let r2 = self.config.map_radius_m.powi(2);
        let mut nearest = Nearest::<MAX_STOP_LINES>::new();
        for (li, line) in self.map.stop_lines.iter().enumerate() {
            let d2 = (line.center[0] - pose.x_m).powi(2) + (line.center[1] - pose.y_m).powi(2);
            if d2 <= r2 {
                nearest.offer(d2, (li as u32, 0));
            }
        }
        let scale = self.config.position_scale_m;
        for (slot, &(li, _)) in nearest.sorted().iter().enumerate() {
            let line = &self.map.stop_lines[li as usize];
            let (lx, ly) = pose.to_local(line.center[0], line.center[1]);
            let (sin, cos) = pose.relative_direction(line.direction);
            let state = self.signal_state(line, t_s);
            let token = &mut out.stop_lines[slot];
            token[..5].copy_from_slice(&[(lx / scale) as f32, (ly / scale) as f32, sin as f32, cos as f32, (line.length_m / scale) as f32]);
            let idx = SIGNAL_STATES.iter().position(|s| *s == state).expect("state listed");
            token[5 + idx] = 1.0;
            out.stop_line_mask[slot] = true;
        }
    }

    /// The canonical state of `group` (a map group index) at `t_s`, as labelled.
    #[inline]
    fn labelled_state(&self, group: usize, t_s: f64) -> CanonicalSignal {
        let timeline = &self.timelines[group];
        match timeline.partition_point(|(t, _)| *t <= t_s) {
            0 => CanonicalSignal::Unknown,
            i => timeline[i - 1].1,
        }
    }

    fn signal_state(&self, line: &map::PreparedStopLine, t_s: f64) -> CanonicalSignal {
        let state = self.labelled_state(line.group, t_s);
        match (self.green, state.is_green()) {
            (GreenResolution::FromProgram, true) => {
                if line.yields_to.iter().any(|&g| self.labelled_state(g, t_s).is_green()) {
                    CanonicalSignal::PermissiveGreen
                } else {
                    CanonicalSignal::ProtectedGreen
                }
            }
            _ => state,
        }
    }

    /// The canonical signal state at `t_s` of every stop line of the map, in map order.
    pub fn stop_line_states(&self, t_s: f64) -> Vec<CanonicalSignal> {
        self.map.stop_lines.iter().map(|l| self.signal_state(l, t_s)).collect()
    }
}

pub(super) fn write_agent_descriptor(out: &mut [f32; AGENT_FEATURES], class: AgentClass, k: &Kinematics, config: &HarmonizeConfig) {
    let classes = AgentClass::ALL.len();
    let class_index = AgentClass::ALL.iter().position(|c| *c == class).expect("class listed");
    out.fill(0.0);
    out[class_index] = 1.0;
    if k.speed_valid {
        out[classes] = (k.speed_mps / config.speed_scale_mps) as f32;
        out[classes + 2] = 1.0;
    }
    if k.yaw_rate_valid {
        out[classes + 1] = k.yaw_rate_rps as f32;
        out[classes + 3] = 1.0;
    }
}
