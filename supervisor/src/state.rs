//! The supervisor's states and the transitions between them (DESIGN.md sections 3-4).

use serde::Serialize;

/// A supervisor state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum SupervisorState {
    /// Connected, waiting for the operator's start.
    Idle,
    /// Robot, safety, sensors, policy and audit checks; F/T zeroing; surface registration.
    Preflight,
    /// A scripted, filtered sweep of the wrist depth camera over the scan region at a safe
    /// height, then the skin-normal confidence map.
    Survey,
    /// A scripted, filtered move to the first scan pose above the scan region.
    Approach,
    /// A scripted, filtered descent along the probe axis to the scanning force.
    Contact,
    /// The policy in the loop.
    Scan,
    /// Holding the probe still (view reached, or paused by the operator).
    Hold,
    /// A scripted, filtered move back along the probe axis, away from the patient.
    Retract,
    /// The session is over.
    Done,
    /// A fault was detected; the arm is being stopped.
    Fault,
    /// The arm is stopped; waiting for the operator's acknowledgement.
    SafeStop,
}

impl SupervisorState {
    /// Every state, in the session's order.
    pub const ALL: [SupervisorState; 11] = [
        Self::Idle,
        Self::Preflight,
        Self::Survey,
        Self::Approach,
        Self::Contact,
        Self::Scan,
        Self::Hold,
        Self::Retract,
        Self::Done,
        Self::Fault,
        Self::SafeStop,
    ];

    /// Name as logged.
    pub fn name(self) -> &'static str {
        match self {
            Self::Idle => "idle",
            Self::Preflight => "preflight",
            Self::Survey => "survey",
            Self::Approach => "approach",
            Self::Contact => "contact",
            Self::Scan => "scan",
            Self::Hold => "hold",
            Self::Retract => "retract",
            Self::Done => "done",
            Self::Fault => "fault",
            Self::SafeStop => "safe_stop",
        }
    }

    /// Whether the tick loop moves the arm (filter, verifier, driver) in this state.
    pub fn moves(self) -> bool {
        matches!(
            self,
            Self::Survey | Self::Approach | Self::Contact | Self::Scan | Self::Hold | Self::Retract
        )
    }

    /// Whether `self -> to` is a legal transition. A fault is legal from every state but
    /// `Done`; everything else follows the session's order.
    pub fn can_go(self, to: SupervisorState) -> bool {
        use SupervisorState::*;
        if to == Fault {
            return !matches!(self, Done | Fault | SafeStop);
        }
        matches!(
            (self, to),
            (Idle, Preflight)
                | (Idle, Done)
                | (Preflight, Survey)
                | (Preflight, Approach)
                | (Preflight, Done)
                | (Survey, Approach)
                | (Survey, Retract)
                | (Survey, Done)
                | (Approach, Contact)
                | (Approach, Scan)
                | (Approach, Retract)
                | (Contact, Scan)
                | (Contact, Retract)
                | (Scan, Hold)
                | (Scan, Retract)
                | (Hold, Scan)
                | (Hold, Retract)
                | (Retract, Done)
                | (Fault, SafeStop)
                | (SafeStop, Retract)
                | (SafeStop, Done)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::SupervisorState::*;

    #[test]
    fn the_session_order_is_legal_and_shortcuts_are_not() {
        for (a, b) in [
            (Idle, Preflight),
            (Preflight, Approach),
            (Preflight, Survey),
            (Survey, Approach),
            (Approach, Scan),
            (Scan, Hold),
            (Hold, Retract),
            (Retract, Done),
            (Scan, Fault),
            (Fault, SafeStop),
            (SafeStop, Retract),
        ] {
            assert!(a.can_go(b), "{a:?} -> {b:?}");
        }
        for (a, b) in [
            (Idle, Scan),
            (Done, Fault),
            (SafeStop, Scan),
            (Fault, Scan),
            (Retract, Scan),
            (Preflight, Scan),
            (Survey, Scan),
        ] {
            assert!(!a.can_go(b), "{a:?} -> {b:?}");
        }
    }
}
