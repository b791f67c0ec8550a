//! A drive's module identity as read from its object dictionary, and the check against the expected assembly.

use kinematics::{Joint, JointKind};

/// CiA 402 device type of a servo drive as the modarm drives report it (0x1000).
pub const DEVICE_TYPE: u32 = 0x0002_0192;

/// What boot reads from one node by SDO.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModuleIdentity {
    /// 0x1000 device type.
    pub device_type: u32,
    /// 0x1018 sub 2 product code: the module size (110, 90, 70).
    pub product_code: u32,
    /// 0x2000 sub 1: 0 rotary, 1 swing, 2 prismatic.
    pub kind: u8,
    /// 0x2000 sub 2: module size.
    pub size: u16,
    /// 0x2000 sub 3: serial number.
    pub serial: u32,
    /// 0x6076 rated torque, mN·m.
    pub rated_torque_mnm: u32,
}

/// The kind code of 0x2000 sub 1.
pub fn kind_code(kind: JointKind) -> u8 {
    match kind {
        JointKind::Rotary => 0,
        JointKind::Swing => 1,
        JointKind::Prismatic => 2,
    }
}

/// The name of a kind code, for messages.
pub fn kind_name(code: u8) -> &'static str {
    match code {
        0 => "rotary",
        1 => "swing",
        2 => "prismatic",
        _ => "unknown kind",
    }
}

/// The numeric size of a catalog size name such as `J110`.
pub fn size_number(size: &str) -> Option<u16> {
    size.trim_start_matches(|c: char| c.is_ascii_alphabetic())
        .parse()
        .ok()
}

impl ModuleIdentity {
    /// Checks this node against the joint the assembly expects there; the
    /// error says what differs, for a message that names the node.
    pub fn check(&self, expected: &Joint) -> Result<(), String> {
        if self.device_type != DEVICE_TYPE {
            return Err(format!(
                "device type is {:#010x}, a modarm drive reports {DEVICE_TYPE:#010x}",
                self.device_type
            ));
        }
        let want_kind = kind_code(expected.kind);
        let want_size = size_number(&expected.size);
        if self.kind != want_kind || Some(self.size) != want_size {
            return Err(format!(
                "module is a J{} {} but the assembly expects a {} {} ({})",
                self.size,
                kind_name(self.kind),
                expected.size,
                kind_name(want_kind),
                expected.name
            ));
        }
        if Some(self.product_code) != want_size.map(u32::from) {
            return Err(format!(
                "product code is {} but the module size is {}",
                self.product_code, self.size
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kinematics::Assembly;

    fn identity_of(j: &Joint) -> ModuleIdentity {
        let size = size_number(&j.size).unwrap();
        ModuleIdentity {
            device_type: DEVICE_TYPE,
            product_code: u32::from(size),
            kind: kind_code(j.kind),
            size,
            serial: 7,
            rated_torque_mnm: 1000,
        }
    }

    #[test]
    fn the_right_modules_pass() {
        let a = Assembly::builtin("paper-6dof").unwrap();
        for j in a.joints() {
            assert_eq!(identity_of(j).check(j), Ok(()));
        }
    }

    #[test]
    fn a_wrong_size_or_kind_is_named() {
        let a = Assembly::builtin("paper-6dof").unwrap();
        let j = &a.joints()[0];
        let mut id = identity_of(j);
        id.size = 70;
        id.product_code = 70;
        let e = id.check(j).unwrap_err();
        assert!(e.contains("J70") && e.contains(&j.size), "{e}");
        let mut id = identity_of(j);
        id.kind = (id.kind + 1) % 3;
        assert!(id.check(j).is_err());
        let mut id = identity_of(j);
        id.device_type = 0x191;
        assert!(id.check(j).unwrap_err().contains("device type"));
    }

    #[test]
    fn sizes_parse() {
        assert_eq!(size_number("J110"), Some(110));
        assert_eq!(size_number("J90"), Some(90));
        assert_eq!(size_number("x"), None);
    }
}
