//! Joint actions: the centralized agent's one discrete choice for N swimmers.
//!
//! Joint action `j` in `0 .. 3^N - 1` encodes the per-swimmer codes `(a_0, ..., a_{N-1})`
//! (0 idle, 1 toggle arm 1, 2 toggle arm 2) as `j = (a_0 + 3 a_1 + 9 a_2 + ...) - 1`: "all
//! idle" (code 0) has no index, and `j = 0` is `(1, 0, ...)`, swimmer 0 toggling arm 1. For
//! two swimmers the 8 joint actions are, in order, (1,0) (2,0) (0,1) (1,1) (2,1) (0,2) (1,2)
//! (2,2).

use crate::error::SwimmerError;

/// Action code: keep both arms as they are.
pub const IDLE: i64 = 0;
/// Action code: toggle arm 1 (the rear arm, spheres 1-2).
pub const TOGGLE_ARM_1: i64 = 1;
/// Action code: toggle arm 2 (the front arm, spheres 2-3).
pub const TOGGLE_ARM_2: i64 = 2;

/// Checks one swimmer's action code.
#[inline]
pub fn check_action(swimmer: usize, value: i64) -> Result<(), SwimmerError> {
    if (IDLE..=TOGGLE_ARM_2).contains(&value) {
        Ok(())
    } else {
        Err(SwimmerError::UnknownAction { swimmer, value })
    }
}

/// Most swimmers whose joint actions fit an `i64` (3^39 < 2^63).
pub const MAX_JOINT_SWIMMERS: usize = 39;

/// Number of joint actions of `n` swimmers, `3^n - 1`.
pub fn n_joint_actions(n: usize) -> Result<u64, SwimmerError> {
    if n > MAX_JOINT_SWIMMERS {
        return Err(SwimmerError::CountOutOfRange {
            name: "n_swimmers",
            value: n as u64,
            low: 1,
            high: MAX_JOINT_SWIMMERS as u64,
            hint: " for joint actions (3^N - 1 must fit 64 bits)",
        });
    }
    Ok(3u64.pow(n as u32) - 1)
}

/// The base-3 code of per-swimmer actions, `a_0 + 3 a_1 + ...` (0 for "all idle"); the pair's
/// step table is indexed by it.
#[inline]
pub fn code(actions: &[i64]) -> u64 {
    actions.iter().rev().fold(0, |acc, &a| 3 * acc + a as u64)
}

/// Writes the per-swimmer codes of joint action `joint` into `out` (one per swimmer).
pub fn decode(joint: i64, out: &mut [i64]) -> Result<(), SwimmerError> {
    let n_actions = n_joint_actions(out.len())?;
    if !(0..n_actions as i64).contains(&joint) {
        return Err(SwimmerError::UnknownJointAction { value: joint, n_actions });
    }
    let mut c = joint + 1;
    for a in out.iter_mut() {
        *a = c % 3;
        c /= 3;
    }
    Ok(())
}

/// The joint action of per-swimmer codes; "all idle" has no index.
pub fn encode(actions: &[i64]) -> Result<i64, SwimmerError> {
    n_joint_actions(actions.len())?;
    for (k, &a) in actions.iter().enumerate() {
        check_action(k, a)?;
    }
    match code(actions) {
        0 => Err(SwimmerError::UnknownJointAction { value: -1, n_actions: n_joint_actions(actions.len())? }),
        c => Ok(c as i64 - 1),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joint_actions_round_trip_in_the_documented_order() {
        let pair: Vec<[i64; 2]> = (0..8)
            .map(|j| {
                let mut a = [0; 2];
                decode(j, &mut a).unwrap();
                a
            })
            .collect();
        assert_eq!(pair, [[1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [0, 2], [1, 2], [2, 2]]);
        let mut a = [0; 5];
        for j in 0..n_joint_actions(5).unwrap() as i64 {
            decode(j, &mut a).unwrap();
            assert_eq!(encode(&a).unwrap(), j);
        }
        assert_eq!(decode(8, &mut [0; 2]), Err(SwimmerError::UnknownJointAction { value: 8, n_actions: 8 }));
        assert!(decode(-1, &mut [0; 2]).is_err());
        assert!(encode(&[0, 0]).is_err());
        assert!(matches!(encode(&[0, 3]), Err(SwimmerError::UnknownAction { swimmer: 1, value: 3 })));
        assert!(n_joint_actions(40).is_err());
        let mut big = [0; 39];
        decode(n_joint_actions(39).unwrap() as i64 - 1, &mut big).unwrap();
        assert!(big.iter().all(|&a| a == 2));
    }
}
