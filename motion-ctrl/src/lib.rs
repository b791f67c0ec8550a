//! motion-ctrl: the Modbus TCP server for the master and the CANopen master of the bus.

pub mod bus_load;
pub mod cycle;
pub mod register_map;
pub mod timing;
