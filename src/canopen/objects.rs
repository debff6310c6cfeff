//! The object dictionary indices the master writes and reads and the simulated drives
//! implement, named once (CiA 301 communication profile, CiA 402 drive profile; see
//! shared/design/canopen.md). The master (`drives::network`), the PDO mappings (`pdo`) and the
//! simulator (`sim`) all use these names, so the two sides of the bus cannot drift apart.

// ---- CiA 301 communication profile (0x1000-0x1FFF) ----

/// Device type (u32): profile number in the low 16 bits (402), additional information above.
pub const DEVICE_TYPE: u16 = 0x1000;
/// Error register (u8), also byte 2 of every EMCY.
pub const ERROR_REGISTER: u16 = 0x1001;
/// Communication cycle period (u32, µs): the SYNC period.
pub const COMMUNICATION_CYCLE_PERIOD: u16 = 0x1006;
/// Manufacturer device name (visible string; a segmented SDO upload).
pub const DEVICE_NAME: u16 = 0x1008;
/// Consumer heartbeat time, sub 1..: node id in bits 16-23, time in ms in bits 0-15.
pub const CONSUMER_HEARTBEAT: u16 = 0x1016;
/// Producer heartbeat time (u16, ms).
pub const PRODUCER_HEARTBEAT: u16 = 0x1017;
/// Identity (vendor id, product code, revision, serial number).
pub const IDENTITY: u16 = 0x1018;
/// Synchronous counter overflow value (u8) of the SYNC producer.
pub const SYNC_COUNTER_OVERFLOW: u16 = 0x1019;
/// RPDO1 communication parameter; RPDO n is `RPDO_COMM + n - 1`.
pub const RPDO_COMM: u16 = 0x1400;
/// RPDO1 mapping parameter; RPDO n is `RPDO_MAP + n - 1`.
pub const RPDO_MAP: u16 = 0x1600;
/// TPDO1 communication parameter; TPDO n is `TPDO_COMM + n - 1`.
pub const TPDO_COMM: u16 = 0x1800;
/// TPDO1 mapping parameter; TPDO n is `TPDO_MAP + n - 1`.
pub const TPDO_MAP: u16 = 0x1A00;

/// Sub-indices of a PDO communication parameter record.
pub mod pdo_comm {
    /// COB-ID (u32; bit 31 set: the PDO is invalid).
    pub const COB_ID: u8 = 1;
    /// Transmission type (u8): 1-240 every n-th SYNC, 0 acyclic on SYNC, 254/255 on event.
    pub const TRANSMISSION_TYPE: u8 = 2;
    /// Inhibit time (u16, 100 µs), TPDOs only.
    pub const INHIBIT_TIME: u8 = 3;
    /// Event timer (u16, ms), TPDOs only.
    pub const EVENT_TIMER: u8 = 5;
}

// ---- CiA 402 drive profile ----

/// Error code (u16) of the last drive fault.
pub const ERROR_CODE: u16 = 0x603F;
/// Controlword (u16).
pub const CONTROLWORD: u16 = 0x6040;
/// Statusword (u16).
pub const STATUSWORD: u16 = 0x6041;
/// Modes of operation (i8).
pub const MODES_OF_OPERATION: u16 = 0x6060;
/// Modes of operation display (i8).
pub const MODES_OF_OPERATION_DISPLAY: u16 = 0x6061;
/// Position actual value (i32, counts).
pub const POSITION_ACTUAL: u16 = 0x6064;
/// Following error window (u32, counts).
pub const FOLLOWING_ERROR_WINDOW: u16 = 0x6065;
/// Following error time out (u16, ms).
pub const FOLLOWING_ERROR_TIMEOUT: u16 = 0x6066;
/// Velocity actual value (i32, counts/s).
pub const VELOCITY_ACTUAL: u16 = 0x606C;
/// Torque actual value (i16, per mille of rated torque).
pub const TORQUE_ACTUAL: u16 = 0x6077;
/// Target position (i32, counts).
pub const TARGET_POSITION: u16 = 0x607A;
/// Home offset (i32, counts).
pub const HOME_OFFSET: u16 = 0x607C;
/// Software position limits: sub 1 minimum, sub 2 maximum (i32, counts).
pub const SOFTWARE_POSITION_LIMITS: u16 = 0x607D;
/// Profile velocity (u32, counts/s).
pub const PROFILE_VELOCITY: u16 = 0x6081;
/// Profile acceleration (u32, counts/s²).
pub const PROFILE_ACCELERATION: u16 = 0x6083;
/// Homing method (i8).
pub const HOMING_METHOD: u16 = 0x6098;
/// Homing speeds: sub 1 to the switch, sub 2 to the zero (u32, counts/s).
pub const HOMING_SPEEDS: u16 = 0x6099;
/// Interpolation time period: sub 1 value (u8), sub 2 power of ten (i8).
pub const INTERPOLATION_TIME_PERIOD: u16 = 0x60C2;
/// Following error actual value (i32, counts).
pub const FOLLOWING_ERROR_ACTUAL: u16 = 0x60F4;
/// Supported drive modes (u32 bit set).
pub const SUPPORTED_DRIVE_MODES: u16 = 0x6502;
