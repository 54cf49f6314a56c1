//! Chunk scheduling: which target pose each tick executes, from the chunks that have arrived.
//!
//! Row `k` of a chunk answering the observation of tick `t` is the target for tick `t + k`.
//! Rows whose tick has passed when the chunk arrives are skipped. Where a new chunk overlaps
//! the plan still executing, [`Blending`] decides what the overlapping ticks get.

use crate::config::Blending;
use hw_ur7e::kinematics::interpolate_pose;
use nalgebra::Isometry3;
use std::collections::BTreeMap;

/// Target poses by tick.
#[derive(Clone, Debug)]
pub struct ChunkPlan {
    blending: Blending,
    freeze_steps: usize,
    targets: BTreeMap<u64, Isometry3<f64>>,
}

impl ChunkPlan {
    /// An empty plan.
    pub fn new(blending: Blending, freeze_steps: usize) -> Self {
        Self {
            blending,
            freeze_steps,
            targets: BTreeMap::new(),
        }
    }

    /// Merges `poses` (row `k` for tick `first_tick + k`) at tick `now`: rows before `now` are
    /// skipped, old targets before `now` are dropped. Returns how many rows were skipped.
    pub fn merge(&mut self, first_tick: u64, poses: &[Isometry3<f64>], now: u64) -> usize {
        self.targets = self.targets.split_off(&now);
        let skipped = now.saturating_sub(first_tick).min(poses.len() as u64) as usize;
        let fresh: Vec<(u64, Isometry3<f64>)> = poses
            .iter()
            .enumerate()
            .skip(skipped)
            .map(|(k, p)| (first_tick + k as u64, *p))
            .collect();
        let Some(&(first_new, _)) = fresh.first() else {
            return skipped;
        };
        match self.blending {
            Blending::LatestOnly => {
                self.targets.split_off(&first_new);
                self.targets.extend(fresh);
            }
            Blending::WeightedAverage => {
                let overlap: Vec<u64> = fresh
                    .iter()
                    .map(|(t, _)| *t)
                    .filter(|t| self.targets.contains_key(t))
                    .collect();
                let m = overlap.len() as f64;
                for (tick, pose) in fresh {
                    let blended = match overlap.iter().position(|t| *t == tick) {
                        // Weight of the new chunk rises linearly over the overlap:
                        // w_i = (i + 1) / (M + 1).
                        Some(i) => interpolate_pose(
                            &self.targets[&tick],
                            &pose,
                            (i as f64 + 1.0) / (m + 1.0),
                        ),
                        None => pose,
                    };
                    self.targets.insert(tick, blended);
                }
            }
            Blending::Freeze => {
                let frozen_until = now + self.freeze_steps as u64;
                for (tick, pose) in fresh {
                    if tick < frozen_until && self.targets.contains_key(&tick) {
                        continue;
                    }
                    self.targets.insert(tick, pose);
                }
                // A frozen prefix is followed by the new chunk only.
                let last_new = first_tick + poses.len() as u64;
                self.targets.split_off(&last_new);
            }
        }
        skipped
    }

    /// The target of `tick`, if the plan has one.
    pub fn target(&self, tick: u64) -> Option<Isometry3<f64>> {
        self.targets.get(&tick).copied()
    }

    /// Targets left at or after `tick`.
    pub fn remaining(&self, tick: u64) -> usize {
        self.targets.range(tick..).count()
    }

    /// Every target from `tick` on, in order.
    pub fn from_tick(&self, tick: u64) -> Vec<Isometry3<f64>> {
        self.targets.range(tick..).map(|(_, p)| *p).collect()
    }

    /// Forgets every target (pause, fault).
    pub fn clear(&mut self) {
        self.targets.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f64) -> Isometry3<f64> {
        Isometry3::translation(x, 0.0, 0.0)
    }

    fn chunk(base: f64, n: usize) -> Vec<Isometry3<f64>> {
        (0..n).map(|k| at(base + k as f64)).collect()
    }

    fn x(plan: &ChunkPlan, tick: u64) -> f64 {
        plan.target(tick).unwrap().translation.vector.x
    }

    #[test]
    fn passed_rows_are_skipped() {
        let mut plan = ChunkPlan::new(Blending::LatestOnly, 0);
        assert_eq!(plan.merge(10, &chunk(0.0, 5), 12), 2);
        assert!(plan.target(11).is_none());
        assert_eq!(x(&plan, 12), 2.0);
        assert_eq!(plan.remaining(12), 3);
        assert_eq!(plan.merge(10, &chunk(0.0, 5), 20), 5);
    }

    #[test]
    fn latest_only_replaces_the_overlap() {
        let mut plan = ChunkPlan::new(Blending::LatestOnly, 0);
        plan.merge(0, &chunk(0.0, 10), 0);
        plan.merge(5, &chunk(100.0, 10), 6);
        assert_eq!(x(&plan, 6), 101.0);
        assert_eq!(x(&plan, 14), 109.0);
        assert!(plan.target(5).is_none());
    }

    #[test]
    fn weighted_average_moves_linearly_to_the_new_chunk() {
        let mut plan = ChunkPlan::new(Blending::WeightedAverage, 0);
        plan.merge(0, &vec![at(0.0); 10], 0);
        plan.merge(7, &vec![at(4.0); 10], 7);
        // Overlap ticks 7, 8, 9: weights 1/4, 2/4, 3/4.
        assert!((x(&plan, 7) - 1.0).abs() < 1e-12);
        assert!((x(&plan, 8) - 2.0).abs() < 1e-12);
        assert!((x(&plan, 9) - 3.0).abs() < 1e-12);
        assert_eq!(x(&plan, 10), 4.0);
    }

    #[test]
    fn freeze_keeps_the_steps_that_execute_during_inference() {
        let mut plan = ChunkPlan::new(Blending::Freeze, 3);
        plan.merge(0, &vec![at(0.0); 10], 0);
        plan.merge(5, &vec![at(9.0); 10], 5);
        assert_eq!(x(&plan, 5), 0.0);
        assert_eq!(x(&plan, 7), 0.0);
        assert_eq!(x(&plan, 8), 9.0);
        assert_eq!(plan.remaining(5), 10);
    }
}
