//! The Modbus register map of DESIGN.md §2.2 as plain data, independent of any Modbus library.
//!
//! The setpoint block (holding registers 0–41) is written by the master; the
//! feedback block is input registers 0–73 and is mirrored read-only as holding
//! registers 1000–1073. Every request is checked in full before anything
//! changes, so a refused request leaves the map as it was.

use proto::modbus::{feedback, setpoint, Feedback, MapError, Setpoints};

/// Most registers one Modbus request may read (Modbus application protocol, FC03/FC04).
pub const MAX_READ: u16 = 125;
/// Most registers one Modbus request may write (FC16).
pub const MAX_WRITE: u16 = 123;
/// Most registers the write part of one FC23 request may carry.
pub const MAX_READ_WRITE_WRITE: u16 = 121;

/// The register image shared by the Modbus server and the bus cycle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RegisterMap {
    /// Holding registers 0–41 as last written by the master; the cycle decodes them each period.
    setpoints: [u16; setpoint::LEN as usize],
    /// The feedback block as last published by the cycle.
    feedback: [u16; feedback::LEN as usize],
}

impl Default for RegisterMap {
    fn default() -> Self {
        Self::new()
    }
}

impl RegisterMap {
    /// A map with every register zero.
    pub fn new() -> Self {
        Self {
            setpoints: [0; setpoint::LEN as usize],
            feedback: [0; feedback::LEN as usize],
        }
    }

    /// The setpoints as the master last wrote them.
    pub fn setpoints(&self) -> Setpoints {
        Setpoints::from_registers(&self.setpoints)
    }

    /// Publishes a new feedback block.
    pub fn set_feedback(&mut self, f: &Feedback) {
        self.feedback = f.to_registers();
    }

    /// FC03: reads holding registers (the setpoints 0–41 or the feedback mirror 1000–1073).
    pub fn read_holding(&self, start: u16, count: u16) -> Result<Vec<u16>, MapError> {
        let range = Self::holding_range(start, count)?;
        Ok(match range {
            Block::Setpoints(a, b) => self.setpoints[a..b].to_vec(),
            Block::Feedback(a, b) => self.feedback[a..b].to_vec(),
        })
    }

    /// FC04: reads input registers (the feedback block 0–73).
    pub fn read_input(&self, start: u16, count: u16) -> Result<Vec<u16>, MapError> {
        check_count(count, MAX_READ)?;
        let (a, b) = within(start, count, 0, feedback::LEN)?;
        Ok(self.feedback[a..b].to_vec())
    }

    /// FC06 and FC16: writes holding registers of the setpoint block.
    pub fn write(&mut self, start: u16, values: &[u16]) -> Result<(), MapError> {
        self.check_write_request(start, values)?;
        self.apply_write(start, values);
        Ok(())
    }

    /// FC23: writes the setpoints, then reads; both parts are checked before either happens.
    pub fn read_write(
        &mut self,
        read_start: u16,
        read_count: u16,
        write_start: u16,
        values: &[u16],
    ) -> Result<Vec<u16>, MapError> {
        self.check_read_write_request(read_start, read_count, write_start, values)?;
        self.apply_write(write_start, values);
        self.read_holding(read_start, read_count)
    }

    /// Checks an FC06/FC16 write without applying it: what [`RegisterMap::write`] would refuse.
    pub fn check_write_request(&self, start: u16, values: &[u16]) -> Result<(), MapError> {
        if values.is_empty() || values.len() > usize::from(MAX_WRITE) {
            return Err(MapError::IllegalValue);
        }
        self.check_write(start, values)
    }

    /// Checks an FC23 without applying it: what [`RegisterMap::read_write`] would refuse.
    pub fn check_read_write_request(
        &self,
        read_start: u16,
        read_count: u16,
        write_start: u16,
        values: &[u16],
    ) -> Result<(), MapError> {
        if values.len() > usize::from(MAX_READ_WRITE_WRITE) || values.is_empty() {
            return Err(MapError::IllegalValue);
        }
        Self::holding_range(read_start, read_count)?;
        self.check_write(write_start, values)
    }

    fn check_write(&self, start: u16, values: &[u16]) -> Result<(), MapError> {
        // A write that touches the feedback mirror, or anything else outside
        // the setpoint block, is an address error whatever the values are.
        within(start, values.len() as u16, 0, setpoint::LEN)?;
        Setpoints::check_write(start, values)
    }

    fn apply_write(&mut self, start: u16, values: &[u16]) {
        let a = usize::from(start);
        self.setpoints[a..a + values.len()].copy_from_slice(values);
    }

    fn holding_range(start: u16, count: u16) -> Result<Block, MapError> {
        check_count(count, MAX_READ)?;
        if let Ok((a, b)) = within(start, count, 0, setpoint::LEN) {
            return Ok(Block::Setpoints(a, b));
        }
        let (a, b) = within(start, count, feedback::MIRROR_BASE, feedback::LEN)?;
        Ok(Block::Feedback(a, b))
    }
}

/// Which block a holding-register range falls in, as indices into it.
enum Block {
    Setpoints(usize, usize),
    Feedback(usize, usize),
}

/// A quantity of 0 or over the function's maximum is exception 03, as the Modbus specification says.
fn check_count(count: u16, max: u16) -> Result<(), MapError> {
    if count == 0 || count > max {
        return Err(MapError::IllegalValue);
    }
    Ok(())
}

/// The range `start..start+count` as indices into a block at `base` of `len` registers.
fn within(start: u16, count: u16, base: u16, len: u16) -> Result<(usize, usize), MapError> {
    let start = u32::from(start);
    let end = start + u32::from(count);
    let (base, len) = (u32::from(base), u32::from(len));
    if start < base || end > base + len {
        return Err(MapError::IllegalAddress);
    }
    Ok(((start - base) as usize, (end - base) as usize))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::modbus::{split_i32, StatusWord};

    #[test]
    fn setpoints_are_written_and_decoded() {
        let mut m = RegisterMap::new();
        m.write(0, &[1, 1, 7, 6]).unwrap();
        m.write(setpoint::target(2), &split_i32(-1_500_000))
            .unwrap();
        let s = m.setpoints();
        assert_eq!(s.mode, 1);
        assert_eq!(s.sequence, 7);
        assert_eq!(s.joint_count, 6);
        assert_eq!(s.target[2], -1_500_000);
        assert_eq!(m.read_holding(0, 4).unwrap(), vec![1, 1, 7, 6]);
    }

    #[test]
    fn feedback_is_readable_as_input_and_mirror() {
        let mut m = RegisterMap::new();
        let f = Feedback {
            status: StatusWord(StatusWord::BUS_OK),
            cycle: 42,
            ..Default::default()
        };
        m.set_feedback(&f);
        assert_eq!(m.read_input(0, 74).unwrap(), f.to_registers().to_vec());
        assert_eq!(m.read_holding(1000, 74).unwrap(), f.to_registers().to_vec());
        assert_eq!(m.read_holding(1003, 1).unwrap(), vec![42]);
    }

    #[test]
    fn addresses_outside_the_map_are_exception_02() {
        let mut m = RegisterMap::new();
        assert_eq!(m.read_holding(42, 1), Err(MapError::IllegalAddress));
        assert_eq!(m.read_holding(40, 3), Err(MapError::IllegalAddress));
        assert_eq!(m.read_holding(999, 2), Err(MapError::IllegalAddress));
        assert_eq!(m.read_holding(1073, 2), Err(MapError::IllegalAddress));
        assert_eq!(m.read_input(74, 1), Err(MapError::IllegalAddress));
        assert_eq!(m.read_input(60, 20), Err(MapError::IllegalAddress));
        assert_eq!(m.write(1000, &[1]), Err(MapError::IllegalAddress));
        assert_eq!(m.write(41, &[0, 0]), Err(MapError::IllegalAddress));
        assert_eq!(m.write(500, &[0]), Err(MapError::IllegalAddress));
        assert_eq!(m, RegisterMap::new(), "a refused request changes nothing");
    }

    #[test]
    fn values_out_of_range_are_exception_03() {
        let mut m = RegisterMap::new();
        assert_eq!(m.write(1, &[2]), Err(MapError::IllegalValue));
        assert_eq!(m.write(0, &[0x0100]), Err(MapError::IllegalValue));
        assert_eq!(m.write(3, &[9]), Err(MapError::IllegalValue));
        assert_eq!(m.read_holding(0, 0), Err(MapError::IllegalValue));
        assert_eq!(m.read_input(0, 126), Err(MapError::IllegalValue));
        assert_eq!(m.write(0, &[]), Err(MapError::IllegalValue));
        assert_eq!(m, RegisterMap::new());
    }

    #[test]
    fn read_write_writes_before_it_reads_and_is_all_or_nothing() {
        let mut m = RegisterMap::new();
        assert_eq!(m.read_write(0, 3, 0, &[1, 0, 9]).unwrap(), vec![1, 0, 9]);
        m.set_feedback(&Feedback {
            last_sequence: 9,
            ..Default::default()
        });
        assert_eq!(m.read_write(1002, 1, 2, &[10]).unwrap(), vec![9]);
        assert_eq!(m.setpoints().sequence, 10);
        // A bad read part refuses the write part too.
        assert_eq!(
            m.read_write(2000, 1, 2, &[11]),
            Err(MapError::IllegalAddress)
        );
        assert_eq!(m.setpoints().sequence, 10);
        // A bad value refuses the whole request.
        assert_eq!(m.read_write(1000, 74, 1, &[5]), Err(MapError::IllegalValue));
        assert_eq!(
            m.read_write(1000, 74, 1000, &[5]),
            Err(MapError::IllegalAddress)
        );
    }
}
