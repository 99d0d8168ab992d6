<!-- A PLUS device-set file for a Polaris Vicra; tracker-server reads it with the config option, e.g.
     "tracker-server config configs/plus-vicra.xml" (two dashes before config and device; XML comments
     cannot contain them). SerialPort may be a /dev path or a PLUS port number (1 = /dev/ttyUSB0); the
     device option overrides it. -->
<PlusConfiguration version="2.1">
  <DataCollection StartupDelaySec="1.0">
    <DeviceSet Name="PlusServer: NDI Polaris Vicra" Description="Stylus + Reference over serial" />
    <Device Id="TrackerDevice" Type="PolarisTracker" SerialPort="/dev/ttyUSB0" BaudRate="115200"
            AcquisitionRate="20" ToolReferenceFrame="Tracker">
      <DataSources>
        <DataSource Type="Tool" Id="Stylus" RomFile="roms/stylus.rom" />
        <DataSource Type="Tool" Id="Reference" RomFile="roms/reference.rom" />
      </DataSources>
      <OutputChannels>
        <OutputChannel Id="TrackerStream">
          <DataSource Id="Stylus" />
          <DataSource Id="Reference" />
        </OutputChannel>
      </OutputChannels>
    </Device>
  </DataCollection>
  <CoordinateDefinitions>
    <Transform From="StylusTip" To="Stylus" Matrix="1 0 0 0  0 1 0 0  0 0 1 -160  0 0 0 1" Error="0" />
  </CoordinateDefinitions>
  <PlusOpenIGTLinkServer MaxNumberOfIgtlMessagesToSend="1" MaxTimeSpentWithProcessingMs="50"
      ListeningPort="18944" SendValidTransformsOnly="true" OutputChannelId="TrackerStream">
    <DefaultClientInfo>
      <MessageTypes>
        <Message Type="TRANSFORM" />
      </MessageTypes>
      <TransformNames>
        <Transform Name="StylusToTracker" />
        <Transform Name="ReferenceToTracker" />
        <Transform Name="StylusToReference" />
        <Transform Name="StylusTipToReference" />
      </TransformNames>
    </DefaultClientInfo>
  </PlusOpenIGTLinkServer>
</PlusConfiguration>
